"""Episode-level splits, cross-fitting folds and the per-step windows every model reads.

`data/windows/<D>/` holds one Parquet part per raw part, with the raw part's file name
(`part-00000.parquet`, ...), and `parts.json` listing them. One row per (episode, t) with:
  split (train/val/test), fold (0..K-1 on train, -1 elsewhere), frame_rows (global row numbers,
  in the raw parts read in order, of frames t-2, t-1, t, padded by repeating the episode's first
  frame), state (the last `state_history` states, standardised, oldest first), target (a_t
  standardised), prev_action (a_{t-1} standardised; a zero raw action at t=0), action (a_t raw).
`norm.json` holds the train-only statistics used.

The stage streams: splits come from the raw index alone, the statistics are a reduce over the
parts (`Moments`), then each part's windows are built and written on their own (an episode never
spans two parts), so it holds one part's states and actions at a time, never the dataset's.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from dmlram.core import layout
from dmlram.core.arrow import from_fixed_list, to_fixed_list
from dmlram.core.atomic import atomic_path
from dmlram.core.errors import ContractError
from dmlram.core.readers import read_json, read_table
from dmlram.data.contract import part_paths, read_meta, read_part, vectors
from dmlram.data.parts import PartCache

if TYPE_CHECKING:  # pandas only for the window stage's splits: imported there (~0.5 s every other stage saves)
    import pandas as pd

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
    import pandas as pd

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


class Moments:
    """Per-column mean and (population) std of rows added batch by batch: float64 means and
    sums of squared deviations merged with Chan et al.'s parallel update, so the statistics of
    the train rows are a reduce over parts, in any grouping, never all rows at once."""

    def __init__(self):
        self.n, self.mean, self.m2 = 0, None, None

    def add(self, x: np.ndarray) -> None:
        if not len(x):
            return
        x = x.astype(np.float64)
        n, mean = len(x), x.mean(axis=0)
        m2 = ((x - mean) ** 2).sum(axis=0)
        if self.n == 0:
            self.n, self.mean, self.m2 = n, mean, m2
            return
        total = self.n + n
        delta = mean - self.mean
        self.mean = self.mean + delta * n / total
        self.m2 = self.m2 + m2 + delta**2 * self.n * n / total
        self.n = total

    def std(self, ddof: int = 0) -> np.ndarray:
        return np.sqrt(self.m2 / (self.n - ddof))

    def scale(self) -> tuple[np.ndarray, np.ndarray]:
        """(mean, std) as float32, a (nearly) constant column's std set to 1."""
        std = self.std()
        return self.mean.astype(np.float32), np.where(std < MIN_STD, 1.0, std).astype(np.float32)


def push_history(queue, item) -> None:
    """Append one observation to a bounded history (a deque of maxlen steps) as the windows pad
    it: an episode's first observation is its own history (the closed-loop policies' form)."""
    if not queue:
        queue.extend([item] * (queue.maxlen - 1))
    queue.append(item)


def history_index(episode: np.ndarray, length: int) -> np.ndarray:
    """(N, length) row numbers of steps t-length+1..t within each row's episode, padded at the start
    by repeating the episode's first row. Rows must be sorted by (episode, step)."""
    n = len(episode)
    rows = np.arange(n)
    starts = np.r_[True, episode[1:] != episode[:-1]]
    first = np.maximum.accumulate(np.where(starts, rows, 0))
    offsets = np.arange(-(length - 1), 1)
    return np.maximum(rows[:, None] + offsets[None, :], first[:, None])


def dataset_splits(meta: dict, window, seed: int) -> pd.DataFrame:
    """Split and fold of every episode, from the raw index alone (episode ids, source splits,
    lengths): no step is read."""
    dataset = meta["dataset"]
    import pandas as pd

    eps = pd.DataFrame(meta["episode_info"])[["episode", "source_split", "steps"]]
    if window.state_history > eps["steps"].max():
        raise ContractError(
            f"window.state_history={window.state_history} is longer than every episode of {dataset} "
            f"(the longest has {eps['steps'].max()} steps); lower window.state_history"
        )
    return assign_splits(eps, window, seed, dataset).set_index("episode")


def norm_statistics(parts, splits: pd.DataFrame, meta: dict, window) -> dict:
    """The train rows' action and state statistics, reduced over `parts` (tables with episode,
    state and action), and what norm.json says of the splits."""
    action, state = Moments(), Moments()
    for table in parts:
        train = splits.loc[table["episode"].to_numpy(), "split"].to_numpy() == "train"
        action.add(vectors(table, "action")[train])
        state.add(vectors(table, "state")[train])
    a_mean, a_std = action.scale()
    s_mean, s_std = state.scale()
    rows = splits.groupby("split")["steps"].sum()
    return {
        "dataset": meta["dataset"],
        "computed_on": "train split only",
        "train_episodes": sorted(int(e) for e in splits.index[splits["split"] == "train"]),
        "train_rows": int(action.n),
        "action_names": meta["action_names"],
        "action_mean": a_mean.tolist(),
        "action_std": a_std.tolist(),
        # dimensions with no variance on train: left unscaled; every model predicts them trivially
        "constant_action_dims": [n for n, s in zip(meta["action_names"], action.std()) if s < MIN_STD],
        "state_names": meta["state_names"],
        "state_mean": s_mean.tolist(),
        "state_std": s_std.tolist(),
        "state_history": window.state_history,
        "frames": FRAMES,
        "episodes_per_split": {s: int((splits["split"] == s).sum()) for s in ("train", "val", "test")},
        "rows_per_split": {s: int(rows.get(s, 0)) for s in ("train", "val", "test")},
        "folds": window.folds,
    }


def part_windows(steps: pa.Table, first_row: int, splits: pd.DataFrame, norm: dict) -> Windows:
    """The windows of one part's steps (whole episodes, sorted by (episode, step)); `first_row`
    is the part's first global row, which frame_rows count from."""
    episode = steps["episode"].to_numpy()
    step = steps["step"].to_numpy()
    state = vectors(steps, "state")
    action = vectors(steps, "action")
    a_mean, a_std = np.asarray(norm["action_mean"], np.float32), np.asarray(norm["action_std"], np.float32)
    state_z = (state - np.asarray(norm["state_mean"], np.float32)) / np.asarray(norm["state_std"], np.float32)
    prev = np.vstack([np.zeros((1, action.shape[1]), np.float32), action[:-1]])
    prev[step == 0] = 0.0  # no previous action at an episode's start: "no motion"
    hist = history_index(episode, norm["state_history"])
    of = splits.loc[episode]
    return Windows(
        episode=episode.astype(np.int32),
        step=step.astype(np.int32),
        split=of["split"].to_numpy().astype(str),
        fold=of["fold"].to_numpy().astype(np.int32),
        frame_rows=(first_row + history_index(episode, FRAMES)).astype(np.int64),
        state=state_z[hist].reshape(len(episode), -1).astype(np.float32),
        target=((action - a_mean) / a_std).astype(np.float32),
        prev_action=((prev - a_mean) / a_std).astype(np.float32),
        action=action.astype(np.float32),
        norm=norm,
    )


def window_dataset(raw_dir, out_dir, window, seed: int) -> dict:
    """The window stage: splits from the index, statistics as a reduce over the raw parts, then
    each part's windows written under the raw part's name; returns the norm."""
    meta = read_meta(raw_dir)
    splits = dataset_splits(meta, window, seed)
    paths = part_paths(raw_dir, meta)

    def parts():  # read twice: the statistics first, then the windows they standardise
        return (read_part(path, ["episode", "step", "state", "action"]) for path in paths)

    norm = norm_statistics(parts(), splits, meta, window)
    with atomic_path(Path(out_dir), is_dir=True) as tmp:
        listed = []
        for entry, steps in zip(meta["parts"], parts()):
            w = part_windows(steps, entry["first_row"], splits, norm)
            pq.write_table(_windows_table(w), tmp / entry["file"])
            listed.append({"file": entry["file"], "rows": len(w)})
        (tmp / PARTS_FILE).write_text(json.dumps(listed, indent=2) + "\n")
        (tmp / layout.NORM_FILE).write_text(json.dumps(norm, indent=2) + "\n")
    return norm


VECTOR_COLUMNS = ("frame_rows", "state", "target", "prev_action", "action")
SCALAR_COLUMNS = ("episode", "step", "split", "fold")


def raw_actions(standardised: np.ndarray, norm: dict) -> np.ndarray:
    """Actions in raw units from the standardised scale of `norm` (the train statistics of
    norm.json): the one inverse of the standardisation above."""
    return np.asarray(standardised) * np.asarray(norm["action_std"]) + np.asarray(norm["action_mean"])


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
        return raw_actions(standardised, self.norm)


def state_features(state_window: np.ndarray, history: int) -> np.ndarray:
    """state_window: (N, history * S) standardised states, oldest first."""
    n = len(state_window)
    parts = [state_window]
    if history > 1:
        parts.append(np.diff(state_window.reshape(n, history, -1), axis=1).reshape(n, -1))
    return np.concatenate(parts, axis=1).astype(np.float32)


PARTS_FILE = layout.WINDOW_PARTS_FILE


def _windows_table(windows: Windows) -> pa.Table:
    cols = {c: pa.array(getattr(windows, c)) for c in SCALAR_COLUMNS}
    for c in VECTOR_COLUMNS:
        cols[c] = to_fixed_list(getattr(windows, c))
    return pa.table(cols)


def read_norm(folder) -> dict:
    path = Path(folder) / layout.NORM_FILE
    if not path.is_file():
        raise ContractError(f"{path}: not found; run `dvc repro` (the window stage writes it)")
    return read_json(path, "the window stage")


def _listed_parts(folder: Path) -> list[dict]:
    listed = folder / PARTS_FILE
    if not listed.is_file() or not (folder / layout.NORM_FILE).is_file():
        raise ContractError(f"{folder}: {PARTS_FILE} or norm.json not found; run `dvc repro` (the window stage writes them)")
    entries = read_json(listed, "the window stage")
    for entry in entries:
        if not (folder / entry["file"]).is_file():
            raise ContractError(f"{folder / entry['file']}: not found (listed in {PARTS_FILE}); run `dvc repro` "
                                "(the window stage writes it)")
    return entries


def _read_window_part(folder: Path, entry: dict, columns: list[str]) -> pa.Table:
    path = folder / entry["file"]
    table = read_table(path, "the window stage", columns=columns)
    if table.num_rows != entry["rows"]:
        raise ContractError(f"{path}: holds {table.num_rows} rows but {PARTS_FILE} says {entry['rows']}; run `dvc repro`")
    return table


def read_window_columns(folder, columns: list[str]) -> pa.Table:
    """Some columns of every window part, in row order."""
    folder = Path(folder)
    return pa.concat_tables([_read_window_part(folder, e, columns) for e in _listed_parts(folder)])


def _column(table: pa.Table, name: str) -> np.ndarray:
    return from_fixed_list(table[name]) if name in VECTOR_COLUMNS else table[name].to_numpy(zero_copy_only=False)


class WindowStore:
    """Some columns of a dataset's windows by global window row, read from the window parts on
    demand into a bounded cache of parts (parts.PartCache): a model that streams over the
    windows holds `cache_parts` parts of them, never the dataset's. `norm` is the stage's."""

    def __init__(self, folder, columns: list[str], cache_parts: int):
        self.folder = Path(folder)
        self._entries = _listed_parts(self.folder)
        self.norm = read_norm(self.folder)
        self.parts = PartCache([e["rows"] for e in self._entries], lambda k: self._read(k, columns), cache_parts)

    def _read(self, k: int, columns: list[str]) -> dict[str, np.ndarray]:
        table = _read_window_part(self.folder, self._entries[k], columns)
        return {c: _column(table, c) for c in columns}

    def __len__(self) -> int:
        return len(self.parts)

    def take(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        return self.parts.take(rows)

    def part_of(self, rows: np.ndarray) -> np.ndarray:
        return self.parts.part_of(rows)

    def chunks(self, columns: list[str]):
        """`columns` (any, not only the store's) of one part at a time, in row order, bypassing the
        cache: for a pass over every row that keeps only a small result of each part."""
        for k in range(len(self._entries)):
            yield self._read(k, columns)


def last_frames(windows) -> np.ndarray:
    """(N,) the global frame row each window ends on (frame t), read a part at a time from a
    WindowStore (or from windows held in memory): 8 bytes per row."""
    return np.concatenate([c["frame_rows"][:, -1] for c in windows.chunks(["frame_rows"])])


@dataclass
class WindowIndex:
    """Which episode, split and fold each window row belongs to, without its data (what
    cross-fitting and the predictions files need; a few bytes per row)."""

    episode: np.ndarray
    step: np.ndarray
    split: np.ndarray
    fold: np.ndarray
    norm: dict

    def __len__(self) -> int:
        return len(self.episode)

    def mask(self, split: str) -> np.ndarray:
        return self.split == split


def read_window_index(folder) -> WindowIndex:
    table = read_window_columns(folder, list(SCALAR_COLUMNS))
    return WindowIndex(**{c: _column(table, c) for c in SCALAR_COLUMNS}, norm=read_norm(folder))


def read_windows(folder, split: str | None = None) -> Windows:
    """Every window row in memory, or with `split` that split's rows only (read a part at a time:
    evaluate holds the test rows, not the dataset)."""
    folder = Path(folder)
    columns = list(SCALAR_COLUMNS + VECTOR_COLUMNS)
    parts = (_read_window_part(folder, e, columns) for e in _listed_parts(folder))
    table = pa.concat_tables([t if split is None else t.filter(pc.equal(t["split"], split)) for t in parts])
    return Windows(**{c: _column(table, c) for c in columns}, norm=read_norm(folder))
