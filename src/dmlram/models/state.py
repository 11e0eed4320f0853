"""Model 2: classical regressors from the state window to the standardised action.

Input: the window's last `window.state_history` states (standardised with train statistics,
oldest first), plus their step-to-step differences (a velocity-like feature a tree cannot form
from the raw values on its own). Both are documented in README.
  rf  -> RandomForestRegressor, multi-output, on at most `state.rf.max_rows` train rows (a seeded
         subsample: a forest's memory and time grow with its rows, and past a few hundred
         thousand rows more of them barely change it)
  sgd -> StandardScaler + SGDRegressor per action dimension (the paper's "gradient descent"),
         streamed: the scaler and the regressors learn with `partial_fit` over batches of rows
         read from the window parts (`state.sgd.buffer_parts` parts shuffled together per epoch),
         so their memory does not grow with the dataset

The rows come from a windows.WindowStore (or windows held in memory, which serve rows the same way).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from sklearn.base import clone
from sklearn.ensemble import RandomForestRegressor
from sklearn.linear_model import SGDRegressor
from sklearn.multioutput import MultiOutputRegressor
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from dmlram.core.errors import ContractError
from dmlram.data.parts import part_buffered_order
from dmlram.data.windows import state_features

BATCH_ROWS = 8192  # rows per partial_fit / predict call: what is held of the windows at a time besides the cache
STATE_COLUMNS = ["state", "target"]


def make_regressor(name: str, state_params, seed: int):
    if name == "rf":
        p = state_params.rf
        return RandomForestRegressor(n_estimators=p.n_estimators, max_depth=p.max_depth,
                                     min_samples_leaf=p.min_samples_leaf, max_features=p.max_features,
                                     max_samples=p.max_samples, n_jobs=-1, random_state=seed)
    p = state_params.sgd
    return SGDRegressor(alpha=p.alpha, max_iter=p.max_iter, tol=p.tol, eta0=p.eta0, random_state=seed)


def cache_parts(name: str, state_params) -> int:
    """Window parts a regressor's store should hold: an SGD epoch reads its shuffle buffer's parts
    and the next group's; the forest reads its subsample and predicts in row order, a part at a time."""
    return 2 * state_params.sgd.buffer_parts if name == "sgd" else 2


def _batches(rows: np.ndarray):
    for i in range(0, len(rows), BATCH_ROWS):
        yield rows[i:i + BATCH_ROWS]


_BLAS = None  # threadpoolctl's controller of this process's BLAS libraries, found once (~2 ms a search)


def one_blas_thread():
    """A context in which numpy's BLAS runs on one thread: its results then do not depend on the
    machine's cores, and the closed loop's forked workers do not oversubscribe them."""
    global _BLAS
    if _BLAS is None:
        from threadpoolctl import ThreadpoolController

        _BLAS = ThreadpoolController()
    return _BLAS.limit(limits=1, user_api="blas")


def predict_in_order(model, x: np.ndarray) -> np.ndarray:
    """model.predict(x), each row's bits independent of the rows beside it and of the run: a
    forest's trees are summed here in their order and divided by their number, as
    RandomForestRegressor.predict does with n_jobs=1. Its own predict with n_jobs=-1 sums them in
    the order its threads finish, so the last bit of a prediction changed from run to run (and DVC
    re-ran whatever read it). No joblib dispatch per tree either (~0.3 ms each: most of a
    closed-loop step's state prediction). An MLP (the privileged control's `mlp` head) predicts
    row by row on one thread: numpy sends a 1-row product to BLAS's gemv and a k-row one to gemm,
    whose last bits differ, so a batch would make one episode's action depend on which episodes
    share its step. Any other model: its own predict."""
    if _is_mlp(model):
        with one_blas_thread():
            rows = [model.predict(row[None]) for row in np.asarray(x)]
        return np.concatenate(rows) if rows else np.zeros((0, model[-1].n_outputs_))
    if not isinstance(model, RandomForestRegressor):
        return model.predict(x)
    if x.ndim != 2 or x.shape[1] != model.n_features_in_:  # the trees' own check is skipped below
        raise ContractError(f"the forest reads {model.n_features_in_} features per row, not {x.shape[1:]}; "
                            "refit it (`dvc repro`) on the inputs it is given")
    x = np.ascontiguousarray(x, dtype=np.float32)  # the trees' dtype, as predict converts it
    y = np.zeros((len(x), model.n_outputs_) if model.n_outputs_ > 1 else len(x), np.float64)
    for tree in model.estimators_:
        y += tree.predict(x, check_input=False)
    y /= len(model.estimators_)
    return y


def _is_mlp(model) -> bool:
    from sklearn.neural_network import MLPRegressor
    from sklearn.pipeline import Pipeline

    return isinstance(model, Pipeline) and isinstance(model[-1], MLPRegressor)


# What a state-model file may hold beyond skops' default trust (scikit-learn's estimators, numpy):
# the forest's trees. A file asking for any other type is refused, not loaded.
TRUSTED_TYPES = ("sklearn.tree._tree.Tree",)


def save_estimator(model, path) -> None:
    """A fitted estimator as a skops file: no pickle, so loading it runs no code from it. The same
    model is written as the same bytes (DVC then sees that nothing changed): `canonical_skops`."""
    import skops.io as sio

    from dmlram.core.atomic import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_bytes(canonical_skops(sio.dumps(model)))


def canonical_skops(data: bytes) -> bytes:
    """A skops file rewritten so that it depends on the model alone: skops names each array's
    file, and marks each shared object, by the object's memory address (`id`), and stamps the
    zip with the time of writing. Here the ids and file names are numbered in the order they first
    appear, and every entry gets one fixed time; `skops.io.loads` reads the result as it was."""
    import io
    import json
    import zipfile

    with zipfile.ZipFile(io.BytesIO(data)) as written:
        entries = {e.filename: (e, written.read(e)) for e in written.infolist()}
    schema = json.loads(entries["schema.json"][1])
    ids: dict = {}
    files: dict = {}

    def renumber(node) -> None:
        if isinstance(node, dict):
            if "__id__" in node:
                node["__id__"] = ids.setdefault(node["__id__"], len(ids) + 1)
            name = node.get("file")
            if isinstance(name, str) and name in entries:
                node["file"] = files.setdefault(name, f"{len(files) + 1}{Path(name).suffix}")
            for value in node.values():
                renumber(value)
        elif isinstance(node, list):
            for value in node:
                renumber(value)

    renumber(schema)
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as rewritten:
        for name, (entry, content) in entries.items():
            stamped = zipfile.ZipInfo(files.get(name, name), date_time=(1980, 1, 1, 0, 0, 0))
            stamped.compress_type, stamped.external_attr = entry.compress_type, entry.external_attr
            rewritten.writestr(stamped, json.dumps(schema).encode() if name == "schema.json" else content)
    return out.getvalue()


def load_estimator(path):
    """The estimator `save_estimator` wrote; a file that needs a type outside TRUSTED_TYPES (and
    skops' defaults) gets a one-line error instead of being loaded."""
    import zipfile

    import skops.io as sio

    try:
        data = Path(path).read_bytes()
        untrusted = sio.get_untrusted_types(data=data)
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:  # a missing, truncated or foreign file
        raise ContractError(f"{path}: not a state-model file this project wrote ({exc}); run `dvc repro`") from exc
    unexpected = sorted(set(untrusted) - set(TRUSTED_TYPES))
    if unexpected:
        raise ContractError(f"{path}: holds types this project never writes ({', '.join(unexpected)}); "
                            "refusing to load it: re-export it with `dvc repro`")
    return sio.loads(data, trusted=list(untrusted))


class StateModel:
    def __init__(self, name: str, store, state_params):
        self.name = name
        self.store = store  # take(rows) -> {"state", "target", ...}; part_of(rows)
        self.history = store.norm["state_history"]
        self.params = state_params
        self.fit_rows: list[dict] = []  # per fit: rows available and used (and SGD's epochs per action dimension)

    def xy(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        taken = self.store.take(rows)
        return state_features(taken["state"], self.history), taken["target"]

    def rows_for_fit(self, train_rows: np.ndarray, seed: int) -> np.ndarray:
        limit = self.params.rf.max_rows if self.name == "rf" else None
        if limit is None or len(train_rows) <= limit:
            return train_rows
        return np.sort(np.random.default_rng(seed).choice(train_rows, limit, replace=False))

    def fit(self, train_rows: np.ndarray, val_rows: np.ndarray, seed: int):
        """A fitted head on the train rows. SGD streams them from the window parts (`_fit_sgd`);
        every other head is fitted on them in memory, as `make_head` builds it. val is unused:
        the forest does not stop early, and the MLP holds out rows of its own."""
        rows = self.rows_for_fit(train_rows, seed)
        record = {"available": int(len(train_rows)), "used": int(len(rows))}
        self.fit_rows.append(record)
        if self.name == "sgd":
            model, record["epochs"] = self._fit_sgd(rows, seed)
            return model
        return self.make_head(seed).fit(*self.xy(rows))

    def make_head(self, seed: int):
        """An unfitted in-memory head, for every head but sgd (which `_fit_sgd` builds per action
        dimension): anything with fit(x, y) returning the fitted model."""
        return make_regressor(self.name, self.params, seed)

    def _fit_sgd(self, rows: np.ndarray, seed: int):
        """SGDRegressor.fit's algorithm over batches: one pass for the scaler, then epochs of
        partial_fit in a seeded shuffle-buffer order, each action dimension stopping as `fit`
        does (its mean loss, measured on each batch before learning from it, not better than the
        best by `tol` for n_iter_no_change epochs) or at max_iter epochs."""
        p = self.params.sgd
        scaler = StandardScaler()
        for batch in _batches(rows):
            scaler.partial_fit(self.xy(batch)[0])
        base = make_regressor("sgd", self.params, seed)
        dims = len(self.store.norm["action_mean"])
        regs = [clone(base) for _ in range(dims)]
        active = np.ones(dims, bool)
        best, stale, epochs = np.full(dims, np.inf), np.zeros(dims, int), np.zeros(dims, int)
        rng, part = np.random.default_rng(seed), self.store.part_of(rows)
        position = np.arange(len(rows))
        for _ in range(p.max_iter):
            loss = np.zeros(dims)
            for batch in _batches(part_buffered_order(rng, position, part, p.buffer_parts)):
                x, y = self.xy(rows[batch])
                x = scaler.transform(x)
                for j in np.flatnonzero(active):
                    seen = hasattr(regs[j], "coef_")
                    loss[j] += 0.5 * float(np.sum((y[:, j] - (regs[j].predict(x) if seen else 0.0)) ** 2))
                    regs[j].partial_fit(x, y[:, j])
            for j in np.flatnonzero(active):
                epochs[j] += 1
                mean = loss[j] / len(rows)
                stale[j] = stale[j] + 1 if mean > best[j] - p.tol else 0
                best[j] = min(best[j], mean)
                active[j] = stale[j] < base.n_iter_no_change
            if not active.any():
                break
        regressor = MultiOutputRegressor(base)
        regressor.estimators_ = regs
        regressor.n_features_in_ = scaler.n_features_in_
        return make_pipeline(scaler, regressor), epochs.tolist()

    def predict(self, model, rows: np.ndarray) -> np.ndarray:
        out = [predict_in_order(model, self.xy(batch)[0]).astype(np.float32) for batch in _batches(np.asarray(rows))]
        return np.concatenate(out) if out else np.zeros((0, len(self.store.norm["action_mean"])), np.float32)
