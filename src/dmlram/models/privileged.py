"""The privileged control: a head on the state window (the scene's `privileged.regressor`, else
the headline's state regressor: `make_controller`) given, beside it, what the scene knows of the
task at the episode's start (`dmlram.sources.scene.Scene.task_features`: the named object's
position and turn and the place target), read from fetch's meta.json (sim only). It sees no
frame and needs no grounding: the named object is given, so it bounds what perception and
language cost a policy with this head and these demonstrations, offline and in the closed loop.
Perceive, then act drives it with estimated poses. Tables call it privileged."""

from __future__ import annotations

import numpy as np

from dmlram.core.errors import ContractError
from dmlram.data.contract import read_index
from dmlram.models.state import StateModel

TASK_NAMES = ("object_x", "object_y", "object_z", "object_turn_sin", "object_turn_cos", "target_x", "target_y")


def task_rows(raw_dir, episode: np.ndarray) -> np.ndarray:
    """(N, len(TASK_NAMES)) float32: each window row's episode's task features (meta.json's
    episode_info `task`, which the sim source records)."""
    meta = read_index(raw_dir)
    if meta.get("source") != "sim":
        raise ContractError(f"{raw_dir}: a {meta.get('source')} dataset; the privileged control needs the scene (sim only)")
    task = {int(e["episode"]): e.get("task") for e in meta["episode_info"]}
    missing = sorted(e for e in set(episode.tolist()) if task.get(e) is None or len(task[e]) != len(TASK_NAMES))
    if missing:
        raise ContractError(f"{raw_dir}/meta.json: no task features for episodes {missing[:5]} (fetched by an older "
                            "version); run `dvc repro` (fetch re-makes them)")
    return np.asarray([task[e] for e in episode.tolist()], np.float32)


def controller_params(name: str, params):
    """The section of the project's params that configures the privileged control's head `name`
    (what make_controller builds it from, and what its preds record)."""
    return params.privileged.mlp if name == "mlp" else getattr(params.state, name)


def make_controller(name: str, params, seed: int):
    """An unfitted head of the privileged control (`Params.controller`): the state models' `rf` or
    `sgd` (dmlram.models.state.make_regressor), or `mlp`: scikit-learn's MLPRegressor (Adam,
    ReLU, stopping early on a tenth of its rows) on standardised inputs, as `MlpController`."""
    from dmlram.models.state import make_regressor

    if name != "mlp":
        return make_regressor(name, params.state, seed)
    return MlpController(controller_params(name, params), seed)


class MlpController:
    """fit(x, y) -> a fitted Pipeline(StandardScaler, MLPRegressor) of `privileged.mlp`. It fits on
    one BLAS thread, so its bytes do not depend on the machine's cores (they do on its BLAS
    kernels: another CPU family can move the last bits), and drops the optimiser's state (Adam's
    moments, twice the weights, which only a further partial_fit would read) before anything saves
    it. `dmlram.models.state.predict_in_order` predicts with it row by row. Its early stopping
    holds out a random tenth of the rows it is given (scikit-learn's), not the val episodes."""

    def __init__(self, hp, seed: int):
        self.hp, self.seed = hp, seed

    def fit(self, x: np.ndarray, y: np.ndarray):
        from sklearn.neural_network import MLPRegressor
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler

        from dmlram.models.state import one_blas_thread

        hp = self.hp
        model = make_pipeline(StandardScaler(), MLPRegressor(
            hidden_layer_sizes=tuple(hp.hidden), alpha=hp.alpha, learning_rate_init=hp.lr, max_iter=hp.max_iter,
            early_stopping=True, n_iter_no_change=hp.patience, random_state=self.seed))
        with one_blas_thread():
            model.fit(x, y)
        model[-1]._optimizer = None
        return model


class PrivilegedModel(StateModel):
    """A StateModel whose rows also carry their episode's task features (`task`: one row per
    window row), appended to the state features; `params` (the project's) also gives the MLP head."""

    def __init__(self, name: str, store, params, task: np.ndarray):
        super().__init__(name, store, params.state)
        self.task, self.project = task, params

    def xy(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x, y = super().xy(rows)
        return privileged_inputs(x, self.task[rows]), y

    def make_head(self, seed: int):
        return make_controller(self.name, self.project, seed)


def privileged_inputs(state_features: np.ndarray, task: np.ndarray) -> np.ndarray:
    """The closed loop's rows as PrivilegedModel.xy builds them in training."""
    return np.hstack([state_features, np.asarray(task, np.float32)])
