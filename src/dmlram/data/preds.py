"""The predictions file format: every training replicate's prediction of every window row of a
dataset, one Parquet file per model (written by the train and fuse stages, read by evaluate,
plot, export and explain), with the model's description in its metadata."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dmlram.core.arrow import from_fixed_list, to_fixed_list
from dmlram.core.atomic import atomic_path
from dmlram.core.errors import ContractError
from dmlram.core.readers import read_table
from dmlram.data.contract import file_metadata
from dmlram.data.windows import WindowIndex, Windows

META_KEY = b"dmlram.preds"


def write_preds(path, windows: Windows | WindowIndex, results, info: dict) -> None:
    """Every replicate's predictions of every row, in one file (a row per replicate and window
    row, replicate-major). `info` describes the model (deterministic facts only: no timings,
    which would change the file's hash on every run); `replicates` is added."""
    results = results if isinstance(results, list) else [results]
    n = len(windows)
    table = pa.table({
        "replicate": pa.array(np.repeat(np.arange(len(results), dtype=np.int32), n)),
        "row": pa.array(np.tile(np.arange(n, dtype=np.int64), len(results))),
        "episode": pa.array(np.tile(windows.episode, len(results))),
        "split": pa.array(np.tile(np.asarray(windows.split), len(results))),
        "produced_by_fold": pa.array(np.concatenate([r.produced_by for r in results])),
        "pred": to_fixed_list(np.concatenate([r.preds for r in results]), np.float32),
    })
    table = table.replace_schema_metadata({META_KEY: json.dumps({**info, "replicates": len(results)})})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def read_preds_info(path, replicates: int | None = None) -> dict:
    """The model's info a predictions file carries (no predictions read); with `replicates`,
    checked to hold that many training replicates."""
    path = Path(path)
    if not path.is_file():
        raise ContractError(f"{path}: not found; run `dvc repro` (a train stage writes it)")
    info = file_metadata(path, META_KEY)
    if info is None or "replicates" not in info:
        raise ContractError(f"{path}: has no prediction metadata of this version (not written by a train stage, "
                            "or before training replicates); re-run `dvc repro`")
    if replicates is not None and info["replicates"] != replicates:
        raise ContractError(f"{path}: holds {info['replicates']} training replicate(s), params say seeds: {replicates}; "
                            "run `dvc repro` (its train stage re-runs)")
    return info


def read_preds(path, windows: Windows | WindowIndex | None = None, split: str | None = None,
               replicates: int | None = None, replicate: int | None = None) -> tuple[np.ndarray, dict]:
    """(predictions (R, N, A), one (N, A) per training replicate; the model's info). With
    `split`, only that split's rows (in row order; then `windows` holds that split's rows, as
    read_windows(..., split) gives them), read without the others. With `replicates`, the file
    must hold that many (params `seeds`). With `replicate`, only that one is read: (N, A)."""
    info = read_preds_info(path, replicates)
    if replicate is not None and not 0 <= replicate < info["replicates"]:
        raise ContractError(f"{path}: has replicates 0..{info['replicates'] - 1}, not {replicate}")
    filters = ([("split", "==", split)] if split else []) + ([("replicate", "==", replicate)] if replicate is not None else [])
    table = read_table(path, "its train stage", columns=["pred", "episode"], filters=filters or None)
    replicates = 1 if replicate is not None else info["replicates"]
    preds = from_fixed_list(table["pred"])
    preds = preds.reshape(replicates, len(preds) // replicates, preds.shape[1])
    episodes = table["episode"].to_numpy().reshape(replicates, -1)
    if windows is not None and (preds.shape[1] != len(windows) or
                                not all(np.array_equal(e, windows.episode) for e in episodes)):
        what = f"{split} rows" if split else "rows"
        raise ContractError(f"{path}: {preds.shape[1]} predictions per replicate do not match the {len(windows)} "
                            f"window {what} (other episodes or another count); re-run its stage (`dvc repro`)")
    return (preds[0] if replicate is not None else preds), info
