"""The privileged control: the headline's state regressor given, beside the state window, what
the scene knows of the task at the episode's start (`dmlram.sources.scene.Scene.task_features`:
the named object's position and turn and the place target), read from fetch's meta.json (sim
only). It sees no frame and needs no grounding: the named object is given, so it bounds what
perception and language cost a policy with this head and these demonstrations, offline and in
the closed loop. Tables call it privileged."""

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


class PrivilegedModel(StateModel):
    """A StateModel whose rows also carry their episode's task features (`task`: one row per
    window row), appended to the state features."""

    def __init__(self, name: str, store, state_params, task: np.ndarray):
        super().__init__(name, store, state_params)
        self.task = task

    def xy(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x, y = super().xy(rows)
        return privileged_inputs(x, self.task[rows]), y


def privileged_inputs(state_features: np.ndarray, task: np.ndarray) -> np.ndarray:
    """The closed loop's rows as PrivilegedModel.xy builds them in training."""
    return np.hstack([state_features, np.asarray(task, np.float32)])
