"""Out-of-fold predictions on train, and a refit on all of train for val and test.

Every prediction for a train row comes from a model fitted without that row's episode (its fold
held out); val and test rows are predicted by the model refitted on all train episodes. The
fusion stage learns only from the train rows' out-of-fold predictions.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Generic, TypeVar

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dmlram.core.arrow import from_fixed_list, to_fixed_list
from dmlram.core.atomic import atomic_path
from dmlram.core.errors import ContractError
from dmlram.data.contract import file_metadata
from dmlram.data.windows import WindowIndex, Windows

log = logging.getLogger(__name__)
META_KEY = b"dmlram.preds"

# fit(train_rows, val_rows, seed) -> fitted; predict(fitted, rows) -> (len(rows), A) standardised.
# `fitted` is whatever the model kind returns (an estimator, or training.Fitted with its curves).
Fitted = TypeVar("Fitted")
FitFn = Callable[[np.ndarray, np.ndarray, int], Fitted]
PredictFn = Callable[[Fitted, np.ndarray], np.ndarray]


@dataclass
class CrossFitResult(Generic[Fitted]):
    preds: np.ndarray  # (N, A) for every window row: out-of-fold on train, the refit's elsewhere
    produced_by: np.ndarray  # (N,) the fold whose model predicted each row; -1 = the refit
    final: Fitted  # what `fit` returned for the refit on all train episodes
    per_fold: dict[int, Fitted]  # what `fit` returned for each fold


def crossfit(windows: Windows | WindowIndex, fit: FitFn[Fitted], predict: PredictFn[Fitted], *, seed: int,
             label: str = "") -> CrossFitResult[Fitted]:
    """Fit once per fold (predicting its held-out train rows) and once on all of train."""
    n, dim = len(windows), len(windows.norm["action_mean"])
    preds = np.full((n, dim), np.nan, np.float32)
    source = np.full(n, -1, np.int32)
    train = windows.mask("train")
    val_rows = np.flatnonzero(windows.mask("val"))
    per_fold = {}
    for k in sorted(set(windows.fold[train].tolist())):
        fit_rows = np.flatnonzero(train & (windows.fold != k))
        held = np.flatnonzero(train & (windows.fold == k))
        per_fold[k] = fit(fit_rows, val_rows, seed + 1 + k)
        preds[held] = predict(per_fold[k], held)
        source[held] = k
        log.info("%s fold %d: fitted on %d rows, predicted %d held-out rows", label, k, len(fit_rows), len(held))
    final = fit(np.flatnonzero(train), val_rows, seed)
    rest = np.flatnonzero(~train)
    preds[rest] = predict(final, rest)
    if not np.isfinite(preds).all():
        raise ContractError(f"{label}: a prediction is missing or not finite")
    return CrossFitResult(preds, source, final, per_fold)


def write_preds(path, windows: Windows | WindowIndex, result: CrossFitResult, info: dict) -> None:
    """`info` describes the model (deterministic facts only: no timings, which would change the
    file's hash on every run)."""
    table = pa.table({
        "row": pa.array(np.arange(len(windows), dtype=np.int64)),
        "episode": pa.array(windows.episode),
        "split": pa.array(windows.split),
        "produced_by_fold": pa.array(result.produced_by),
        "pred": to_fixed_list(result.preds, np.float32),
    })
    table = table.replace_schema_metadata({META_KEY: json.dumps(info)})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def read_preds_info(path) -> dict:
    """The model's info a predictions file carries (no predictions read)."""
    path = Path(path)
    if not path.is_file():
        raise ContractError(f"{path}: not found; run `dvc repro` (a train stage writes it)")
    info = file_metadata(path, META_KEY)
    if info is None:
        raise ContractError(f"{path}: has no prediction metadata (not written by a train stage); re-run `dvc repro`")
    return info


def read_preds(path, windows: Windows | WindowIndex | None = None, split: str | None = None) -> tuple[np.ndarray, dict]:
    """(predictions, the model's info). With `split`, only that split's rows (in row order; then
    `windows` holds that split's rows, as read_windows(..., split) gives them), read without
    the others."""
    info = read_preds_info(path)
    table = pq.read_table(path, columns=["pred", "episode"], filters=[("split", "==", split)] if split else None)
    preds = from_fixed_list(table["pred"])
    if windows is not None and (len(preds) != len(windows) or
                                not np.array_equal(table["episode"].to_numpy(), windows.episode)):
        what = f"{split} rows" if split else "rows"
        raise ContractError(f"{path}: {len(preds)} predictions do not match the {len(windows)} window {what} "
                            "(other episodes or another count); re-run its stage (`dvc repro`)")
    return preds, info
