"""Out-of-fold predictions on train, and a refit on all of train for val and test.

Every prediction for a train row comes from a model fitted without that row's episode (its fold
held out); val and test rows are predicted by the model refitted on all train episodes. The
fusion stage learns only from the train rows' out-of-fold predictions.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .atomic import atomic_path
from .errors import ContractError
from .windows import Windows

log = logging.getLogger(__name__)
META_KEY = b"dmlram.preds"

# fit(train_rows, val_rows, seed) -> model; predict(model, rows) -> (len(rows), A) standardised
FitFn = Callable[[np.ndarray, np.ndarray, int], Any]
PredictFn = Callable[[Any, np.ndarray], np.ndarray]


def crossfit(windows: Windows, fit: FitFn, predict: PredictFn, seed: int, label: str = "") -> tuple[np.ndarray, np.ndarray, Any]:
    """Returns (predictions for every window row, the fold that produced each (-1 = refit), refit model)."""
    n, dim = windows.target.shape
    preds = np.full((n, dim), np.nan, np.float32)
    source = np.full(n, -1, np.int32)
    train = windows.mask("train")
    val_rows = np.flatnonzero(windows.mask("val"))
    folds = sorted(set(windows.fold[train].tolist()))
    for k in folds:
        fit_rows = np.flatnonzero(train & (windows.fold != k))
        held = np.flatnonzero(train & (windows.fold == k))
        model = fit(fit_rows, val_rows, seed + 1 + k)
        preds[held] = predict(model, held)
        source[held] = k
        log.info("%s fold %d: fitted on %d rows, predicted %d held-out rows", label, k, len(fit_rows), len(held))
    final = fit(np.flatnonzero(train), val_rows, seed)
    rest = np.flatnonzero(~train)
    preds[rest] = predict(final, rest)
    if not np.isfinite(preds).all():
        raise ContractError(f"{label}: a prediction is missing or not finite")
    return preds, source, final


def write_preds(path, windows: Windows, preds: np.ndarray, produced_by: np.ndarray, info: dict) -> None:
    table = pa.table({
        "row": pa.array(np.arange(len(windows), dtype=np.int64)),
        "episode": pa.array(windows.episode),
        "split": pa.array(windows.split),
        "produced_by_fold": pa.array(produced_by),
        "pred": pa.FixedSizeListArray.from_arrays(pa.array(preds.reshape(-1).astype(np.float32)), preds.shape[1]),
    })
    table = table.replace_schema_metadata({META_KEY: json.dumps(info)})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def read_preds(path, windows: Windows | None = None) -> tuple[np.ndarray, dict]:
    path = Path(path)
    if not path.is_file():
        raise ContractError(f"{path}: not found; run `dvc repro` (a train stage writes it)")
    table = pq.read_table(path)
    info = json.loads(table.schema.metadata[META_KEY])
    col = table["pred"].combine_chunks()
    preds = col.values.to_numpy().reshape(len(col), col.type.list_size)
    if windows is not None and len(preds) != len(windows):
        raise ContractError(f"{path}: {len(preds)} predictions for {len(windows)} windows; re-run its stage (`dvc repro`)")
    return preds, info
