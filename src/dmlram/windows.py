"""Episode-level splits, cross-fitting folds and the per-step windows every model reads.

`data/windows/<D>/windows.parquet` has one row per (episode, t) with:
  split (train/val/test), fold (0..K-1 on train, -1 elsewhere), frame_rows (row numbers in
  steps.parquet of frames t-2, t-1, t, padded by repeating the episode's first frame),
  state (the last `state_history` states, standardised, oldest first), target (a_t standardised),
  prev_action (a_{t-1} standardised; a zero raw action at t=0), action (a_t raw).
`norm.json` holds the train-only statistics used.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from .arrow import from_fixed_list, to_fixed_list
from .atomic import atomic_path
from .contract import vectors
from .errors import ContractError

FRAMES = 3  # the paper's image history: t-2, t-1, t
SOURCE_TEST_SPLITS = ("test",)  # a source's own held-out split stays held out
MIN_STD = 1e-6  # a constant dimension is left unscaled rather than divided by ~0


def split_counts(n: int, val_fraction: float, test_fraction: float, has_test: bool) -> tuple[int, int]:
    n_test = 0 if has_test else max(1, round(test_fraction * n))
    n_val = max(1, round(val_fraction * n))
    return n_val, n_test


def assign_splits(episodes: pd.DataFrame, window, seed: int, dataset: str) -> pd.DataFrame:
    """episodes: one row per episode with `episode` and `source_split`. Adds split and fold."""
    from sklearn.model_selection import KFold, train_test_split  # here: sklearn costs 2 s to import

    eps = episodes.sort_values("episode").reset_index(drop=True)
    own_test = eps["source_split"].isin(SOURCE_TEST_SPLITS).to_numpy()
    pool = eps.loc[~own_test, "episode"].to_numpy()
    n_val, n_test = split_counts(len(pool), window.val_fraction, window.test_fraction, own_test.any())
    need = window.folds + n_val + n_test
    if len(pool) < need or (len(pool) - n_val - n_test) < window.folds:
        raise ContractError(
            f"{dataset}: {len(pool)} episode(s) outside a test split, the split needs at least "
            f"{window.folds + 1 + (0 if own_test.any() else 1)} (window.folds={window.folds} to train on, "
            f"at least 1 for val{'' if own_test.any() else ', 1 for test'}); fetch more episodes or lower window.folds"
        )
    rest, test = (pool, np.array([], int)) if n_test == 0 else train_test_split(
        pool, test_size=n_test, random_state=seed)
    train, val = train_test_split(rest, test_size=n_val, random_state=seed + 1)
    split = pd.Series("test", index=eps["episode"])
    split[train] = "train"
    split[val] = "val"
    fold = pd.Series(-1, index=eps["episode"])
    train_sorted = np.sort(train)
    for k, (_, held) in enumerate(KFold(window.folds, shuffle=True, random_state=seed).split(train_sorted)):
        fold[train_sorted[held]] = k
    eps["split"] = split.loc[eps["episode"]].to_numpy()
    eps["fold"] = fold.loc[eps["episode"]].to_numpy().astype(np.int32)
    return eps


def _stats(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean = x.mean(axis=0)
    std = x.std(axis=0)
    return mean, np.where(std < MIN_STD, 1.0, std)


def history_index(episode: np.ndarray, length: int) -> np.ndarray:
    """(N, length) row numbers of steps t-length+1..t within each row's episode, padded at the start
    by repeating the episode's first row. Rows must be sorted by (episode, step)."""
    n = len(episode)
    rows = np.arange(n)
    starts = np.r_[True, episode[1:] != episode[:-1]]
    first = np.maximum.accumulate(np.where(starts, rows, 0))
    offsets = np.arange(-(length - 1), 1)
    return np.maximum(rows[:, None] + offsets[None, :], first[:, None])


def build_windows(steps: pa.Table, meta: dict, window, seed: int) -> Windows:
    dataset = meta["dataset"]
    episode = steps["episode"].to_numpy()
    step = steps["step"].to_numpy()
    lengths = np.bincount(episode)
    if window.state_history > lengths.max():
        raise ContractError(
            f"window.state_history={window.state_history} is longer than every episode of {dataset} "
            f"(the longest has {lengths.max()} steps); lower window.state_history"
        )
    state = vectors(steps, "state")
    action = vectors(steps, "action")
    eps = pd.DataFrame({"episode": episode, "source_split": steps["source_split"].to_numpy(zero_copy_only=False)})
    eps = assign_splits(eps.drop_duplicates("episode"), window, seed, dataset)
    split = eps.set_index("episode").loc[episode, "split"].to_numpy()
    fold = eps.set_index("episode").loc[episode, "fold"].to_numpy()

    train = split == "train"
    a_mean, a_std = _stats(action[train])
    constant = [name for name, s in zip(meta["action_names"], action[train].std(axis=0)) if s < MIN_STD]
    s_mean, s_std = _stats(state[train])
    state_z = (state - s_mean) / s_std
    target = (action - a_mean) / a_std
    prev = np.vstack([np.zeros((1, action.shape[1]), np.float32), action[:-1]])
    prev[step == 0] = 0.0  # no previous action at an episode's start: "no motion"
    prev_z = (prev - a_mean) / a_std

    hist = history_index(episode, window.state_history)
    windows = Windows(
        episode=episode.astype(np.int32),
        step=step.astype(np.int32),
        split=split.astype(str),
        fold=fold.astype(np.int32),
        frame_rows=history_index(episode, FRAMES).astype(np.int64),
        state=state_z[hist].reshape(len(episode), -1).astype(np.float32),
        target=target.astype(np.float32),
        prev_action=prev_z.astype(np.float32),
        action=action.astype(np.float32),
    )
    norm = {
        "dataset": dataset,
        "computed_on": "train split only",
        "train_episodes": sorted(int(e) for e in eps.loc[eps["split"] == "train", "episode"]),
        "train_rows": int(train.sum()),
        "action_names": meta["action_names"],
        "action_mean": a_mean.tolist(),
        "action_std": a_std.tolist(),
        # dimensions with no variance on train: left unscaled; every model predicts them trivially
        "constant_action_dims": constant,
        "state_names": meta["state_names"],
        "state_mean": s_mean.tolist(),
        "state_std": s_std.tolist(),
        "state_history": window.state_history,
        "frames": FRAMES,
        "episodes_per_split": {s: int((eps["split"] == s).sum()) for s in ("train", "val", "test")},
        "rows_per_split": {s: int((split == s).sum()) for s in ("train", "val", "test")},
        "folds": window.folds,
    }
    windows.norm = norm
    return windows


VECTOR_COLUMNS = ("frame_rows", "state", "target", "prev_action", "action")
SCALAR_COLUMNS = ("episode", "step", "split", "fold")


@dataclass
class Windows:
    """All window rows of one dataset, as aligned arrays (row i of each is window i)."""

    episode: np.ndarray
    step: np.ndarray
    split: np.ndarray
    fold: np.ndarray
    frame_rows: np.ndarray  # (N, FRAMES) int64
    state: np.ndarray  # (N, state_history * S)
    target: np.ndarray  # (N, A) standardised
    prev_action: np.ndarray  # (N, A) standardised
    action: np.ndarray  # (N, A) raw
    norm: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.episode)

    def mask(self, split: str) -> np.ndarray:
        return self.split == split

    def to_raw(self, standardised: np.ndarray) -> np.ndarray:
        return standardised * np.asarray(self.norm["action_std"]) + np.asarray(self.norm["action_mean"])


def state_features(state_window: np.ndarray, history: int) -> np.ndarray:
    """state_window: (N, history * S) standardised states, oldest first."""
    n = len(state_window)
    parts = [state_window]
    if history > 1:
        parts.append(np.diff(state_window.reshape(n, history, -1), axis=1).reshape(n, -1))
    return np.concatenate(parts, axis=1).astype(np.float32)


def write_windows(folder, windows: Windows) -> None:
    folder = Path(folder)
    cols = {c: pa.array(getattr(windows, c)) for c in SCALAR_COLUMNS}
    for c in VECTOR_COLUMNS:
        cols[c] = to_fixed_list(getattr(windows, c))
    with atomic_path(folder, is_dir=True) as tmp:
        pq.write_table(pa.table(cols), tmp / "windows.parquet")
        (tmp / "norm.json").write_text(json.dumps(windows.norm, indent=2) + "\n")


def read_norm(folder) -> dict:
    path = Path(folder) / "norm.json"
    if not path.is_file():
        raise ContractError(f"{path}: not found; run `dvc repro` (the window stage writes it)")
    return json.loads(path.read_text())


def read_windows(folder) -> Windows:
    folder = Path(folder)
    file = folder / "windows.parquet"
    if not file.is_file() or not (folder / "norm.json").is_file():
        raise ContractError(f"{folder}: windows.parquet or norm.json not found; run `dvc repro` (the window stage writes them)")
    table = pq.read_table(file)
    values = {c: table[c].to_numpy(zero_copy_only=False) for c in SCALAR_COLUMNS}
    for c in VECTOR_COLUMNS:
        values[c] = from_fixed_list(table[c])
    return Windows(**values, norm=json.loads((folder / "norm.json").read_text()))
