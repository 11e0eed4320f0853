"""Tables stored as parts (files read in order, global row numbers across them): a bounded cache
of parts that serves rows by global row number (`PartCache`, under features.FrameStore and
windows.WindowStore), and the shuffle buffer over parts that epochs of training follow."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable

import numpy as np


class PartCache:
    """Rows by global row number, for a table stored as parts of `sizes` rows: part k is read on
    demand by `load(k)` (a dict of column arrays, `sizes[k]` rows each) and held in a cache of at
    most `cache_parts` parts, least recently used out, so a reader holds that many parts, never
    the table."""

    def __init__(self, sizes: list[int], load: Callable[[int], dict[str, np.ndarray]], cache_parts: int):
        self.offsets = np.cumsum([0, *sizes])
        self.load = load
        self.cache_parts = max(1, cache_parts)
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self.reads = 0  # parts read so far (more than the parts means the cache was too small)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    @property
    def held(self) -> int:
        return len(self._cache)

    def part_of(self, rows: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.offsets, rows, side="right") - 1

    def part(self, k: int) -> dict[str, np.ndarray]:
        if k in self._cache:
            self._cache.move_to_end(k)
            return self._cache[k]
        columns = self.load(k)
        self.reads += 1
        self._cache[k] = columns
        while len(self._cache) > self.cache_parts:
            self._cache.popitem(last=False)
        return columns

    def take(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """Each column at global `rows`, in the order given (any order; each part read at most once)."""
        rows = np.asarray(rows, np.int64)
        if len(rows) and (rows.min() < 0 or rows.max() >= len(self)):
            raise IndexError(f"rows {rows.min()}..{rows.max()} outside 0..{len(self) - 1}")
        part = self.part_of(rows)
        out: dict[str, np.ndarray] = {}
        for k in np.unique(part) if len(rows) else [0]:
            columns, chosen = self.part(int(k)), part == k
            for name, values in columns.items():
                if name not in out:
                    out[name] = np.empty((len(rows), *values.shape[1:]), values.dtype)
                out[name][chosen] = values[rows[chosen] - self.offsets[k]]
        return out


def part_buffered_order(rng: np.random.Generator, idx: np.ndarray, part: np.ndarray, buffer_parts: int) -> np.ndarray:
    """One epoch's order of rows `idx` (`part[i]`: the part row i's data live in): the parts in a
    random order, `buffer_parts` at a time, the rows of each group shuffled together - a shuffle
    buffer over parts, as tf.data and WebDataset do, so an epoch holds a group's parts at a time.
    With at most `buffer_parts` parts it is one permutation of all rows: a global shuffle."""
    groups = np.unique(part[idx])
    if len(groups) <= buffer_parts:
        return rng.permutation(idx)
    visit = rng.permutation(groups)
    return np.concatenate([rng.permutation(idx[np.isin(part[idx], visit[g:g + buffer_parts])])
                           for g in range(0, len(visit), buffer_parts)])


def buffered_order(part: np.ndarray, buffer_parts: int) -> Callable[[np.random.Generator, np.ndarray], np.ndarray]:
    """An epoch-order function for rows whose data live in parts `part[row]` (part_buffered_order)."""
    return lambda rng, idx: part_buffered_order(rng, idx, part, buffer_parts)
