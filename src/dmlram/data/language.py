"""The instructions' embeddings of a dataset (`data/language/<D>/`, the embed_language stage):
each distinct instruction embedded once per encoder, and which instruction every raw row holds.

  instructions.parquet   one row per raw row (global order): instruction_id
  <encoder>.parquet      one row per distinct instruction (and, for a sim dataset, every one
                         its scene can give): instruction, embedding (float32);
                         the encoder's description in its metadata
  not_run.json           instead of both, where the dataset's instructions tell nothing apart
                         (none, or one for every episode): why (the tables say it)
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dmlram.core import layout
from dmlram.core.arrow import from_fixed_list, to_fixed_list
from dmlram.core.errors import ContractError
from dmlram.core.readers import read_table
from dmlram.data.contract import file_metadata

META_KEY = b"dmlram.language"
IDS_FILE = "instructions.parquet"


def encoder_file(encoder: str) -> str:
    return f"{encoder}.parquet"


def write_ids(folder: Path, ids: np.ndarray) -> None:
    pq.write_table(pa.table({"instruction_id": pa.array(ids.astype(np.int32))}), folder / IDS_FILE)


def write_embeddings(folder: Path, encoder: str, texts: list[str], embeddings: np.ndarray, info: dict) -> None:
    table = pa.table({"instruction": pa.array(texts, pa.string()), "embedding": to_fixed_list(embeddings, np.float32)})
    pq.write_table(table.replace_schema_metadata({META_KEY: json.dumps(info)}), folder / encoder_file(encoder))


def not_run_reason(folder) -> str | None:
    """Why a dataset has no language embeddings, or None when it has them."""
    path = Path(folder) / layout.NOT_RUN_FILE
    return json.loads(path.read_text())["reason"] if path.is_file() else None


class Instructions:
    """The embedding of the instruction of any raw row, for one encoder."""

    def __init__(self, folder, encoder: str):
        folder = Path(folder)
        path = folder / encoder_file(encoder)
        if not path.is_file() or not (folder / IDS_FILE).is_file():
            raise ContractError(f"{path}: not found; run `dvc repro` (embed_language writes it)")
        table = read_table(path, "embed_language")
        self.texts = table["instruction"].to_pylist()
        self.embeddings = from_fixed_list(table["embedding"]).astype(np.float32)
        self.ids = read_table(folder / IDS_FILE, "embed_language")["instruction_id"].to_numpy()
        self.info = file_metadata(path, META_KEY) or {}
        self.dim = self.embeddings.shape[1]

    def of_rows(self, raw_rows: np.ndarray) -> np.ndarray:
        """(N, dim) embeddings of the instructions at these global raw row numbers."""
        return self.embeddings[self.ids[np.asarray(raw_rows)]]

    def embed(self, texts: list[str]) -> np.ndarray:
        """(N, dim): the embeddings of these instructions, looked up (the closed loop's, for a sim
        scene every one it can give was embedded); a text the table lacks is one clear error."""
        return self.embeddings[self.ids_of(texts)]

    def ids_of(self, texts: list[str]) -> np.ndarray:
        """Each instruction's row in the table (what `ids` holds per raw row)."""
        row = {t: i for i, t in enumerate(self.texts)}
        missing = [t for t in texts if t not in row]
        if missing:
            raise ContractError(f"instruction {missing[0]!r} was not embedded by embed_language (its table holds the "
                                "dataset's instructions and its sim scene's); run `dvc repro`")
        return np.array([row[t] for t in texts], np.int64)

    def for_windows(self, frame_rows: np.ndarray) -> WindowInstructions:
        """The instructions of window rows (each window's at its step t, its last frame's row),
        held as one id per row and the table of distinct embeddings."""
        return WindowInstructions(self.ids[np.asarray(frame_rows)[:, -1]], self.embeddings)


class WindowInstructions:
    """`take(rows)` -> (len(rows), dim) float32: the instruction embedding of window rows."""

    def __init__(self, ids: np.ndarray, embeddings: np.ndarray):
        self.ids, self.embeddings, self.dim = ids, embeddings, embeddings.shape[1]

    def take(self, rows) -> np.ndarray:
        return self.embeddings[self.ids[np.asarray(rows)]]
