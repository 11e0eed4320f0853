"""The pair of helpers for fixed-size-list columns <-> 2-D numpy arrays, used by every file
format here (steps, windows, features, predictions)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa


def to_fixed_list(matrix: np.ndarray, dtype=None) -> pa.FixedSizeListArray:
    """(N, D) array -> a column of N fixed-size lists of length D."""
    matrix = np.asarray(matrix, dtype=dtype)
    if matrix.ndim != 2:
        raise ValueError(f"expected a 2-D array, got shape {matrix.shape}")
    return pa.FixedSizeListArray.from_arrays(pa.array(matrix.reshape(-1)), matrix.shape[1])


def from_fixed_list(column: pa.Array | pa.ChunkedArray) -> np.ndarray:
    """A fixed-size-list column -> (N, D) array (zero-copy where Arrow allows)."""
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    width = column.type.list_size
    values = column.flatten().to_numpy(zero_copy_only=False)  # flatten() honours the array's offset
    return values.reshape(len(column), width)
