"""In-memory twins of the stages' part-wise writers and readers, for tests: a dataset written in
one process, windows built and held in memory as one part. The stages stream part by part
(dmlram.sources.fetch, dmlram.data.windows.window_dataset); tests/test_windows.py checks that
the two give the same windows."""

from __future__ import annotations

import itertools
import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dmlram.core.atomic import atomic_path
from dmlram.data.contract import Episode, finish_parts, write_part
from dmlram.data.windows import PARTS_FILE, VECTOR_COLUMNS, Windows, _windows_table, dataset_splits, norm_statistics, part_windows


def write_episodes(out_dir, meta: dict, episodes: Iterable[Episode], on_bad: str = "drop",
                   episodes_per_part: int = 8) -> dict:
    """Write episodes in one process, `episodes_per_part` to a part; ids are their order here.
    On error nothing is left in out_dir (the fetch stage itself resumes; see stages/fetch.py)."""
    out_dir = Path(out_dir)
    summaries = []
    numbered = enumerate(episodes)
    try:
        while True:
            block = list(itertools.islice(numbered, episodes_per_part))
            if not block:
                break
            summaries.append(write_part(out_dir, len(summaries), meta, block, on_bad=on_bad))
        return finish_parts(out_dir, meta, summaries)
    except BaseException:
        for s in summaries:
            (out_dir / s["file"]).unlink(missing_ok=True)
        raise



class MemoryWindows(Windows):
    """Windows held in memory that models can read like a WindowStore (one part)."""

    # the row source of a WindowStore, for windows held in memory (one part)
    def take(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        return {c: getattr(self, c)[rows] for c in VECTOR_COLUMNS}

    def part_of(self, rows: np.ndarray) -> np.ndarray:
        return np.zeros(len(rows), np.int64)

    def chunks(self, columns: list[str]):
        yield {c: getattr(self, c) for c in columns}


def build_windows(steps: pa.Table, meta: dict, window, seed: int) -> MemoryWindows:
    """All windows of a steps table in memory (one part): what the stage streams part by part."""
    splits = dataset_splits(meta, window, seed)
    norm = norm_statistics([steps], splits, meta, window)
    return in_memory(part_windows(steps, 0, splits, norm))


def write_windows(folder, windows: Windows) -> None:
    """Windows held in memory, as one part (the stage writes one per raw part: window_dataset)."""
    with atomic_path(Path(folder), is_dir=True) as tmp:
        pq.write_table(_windows_table(windows), tmp / "part-00000.parquet")
        (tmp / PARTS_FILE).write_text(json.dumps([{"file": "part-00000.parquet", "rows": len(windows)}]) + "\n")
        (tmp / "norm.json").write_text(json.dumps(windows.norm, indent=2) + "\n")


def in_memory(windows: Windows) -> MemoryWindows:
    """Windows read with `read_windows`, readable like a WindowStore."""
    return MemoryWindows(**{f: getattr(windows, f) for f in windows.__dataclass_fields__})
