"""The features file: `data/features/<D>/<B>.parquet`.

Column `embedding` (fixed-size float32 list), row i being frame i of steps.parquet; its
metadata (key `dmlram.features`) says which weights, input size, precision and device were
really used: deterministic facts only (how fast it ran goes to the stage's timing file), so an
identical re-run gives an identical file. Written by dmlram.embedder.featurize; read without
torch, so the stages that only read features do not pay for importing it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from .arrow import from_fixed_list
from .contract import file_metadata
from .errors import ContractError

META_KEY = b"dmlram.features"
# the features metadata names torch dtypes; params and labels name precisions
PRECISIONS = {"float32": "fp32", "bfloat16": "bf16"}


def read_features(path) -> tuple[np.ndarray, dict]:
    path = Path(path)
    if not path.is_file():
        raise ContractError(f"{path}: not found; run `dvc repro` (the featurize stage writes it)")
    info = file_metadata(path, META_KEY)
    if info is None:
        raise ContractError(f"{path}: has no featurize metadata; re-run `dvc repro`")
    return from_fixed_list(pq.read_table(path, columns=["embedding"])["embedding"]), info


def embedded_with(info: dict) -> str:
    """How features were computed, for tables and figures: precision and hardware, e.g.
    'bf16 on Intel(R) Xeon(R) ... (amx)'. Hardware is an input: bf16 and fp32, or two CPUs,
    give slightly different embeddings and so slightly different metrics."""
    precision = PRECISIONS.get(info["precision"], info["precision"])
    return f"{precision} on {info.get('hardware', info['device'])}"
