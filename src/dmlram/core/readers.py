"""Reading the project's own JSON and Parquet files with the project's error: a damaged file (cut
short, overwritten, another format) reaches the user as one line naming the file and how to get
it back, not as a library's traceback from deep inside a stage."""

from __future__ import annotations

import json
from pathlib import Path

from dmlram.core.errors import ContractError

RESTORE = "`dvc checkout` restores it from the cache, or `dvc repro` re-makes it"


def damaged(path, what: str, exc: BaseException, writer: str) -> ContractError:
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return ContractError(f"{path}: damaged, not {what} ({type(exc).__name__}: {first}); {RESTORE} ({writer} writes it)")


def file_sha256(path) -> str:
    """The sha256 of a file's bytes, read in blocks."""
    import hashlib

    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def read_json(path, writer: str):
    """A JSON file this project wrote; `writer`: the stage that writes it, for the error."""
    try:
        return json.loads(Path(path).read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise damaged(path, "valid JSON", exc, writer) from None


def read_table(path, writer: str, **kwargs):
    """pyarrow.parquet.read_table of a Parquet file this project wrote."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.read_table(path, **kwargs)
    except (pa.ArrowInvalid, pa.ArrowIOError, OSError) as exc:
        if not Path(path).is_file():
            raise
        raise damaged(path, "a readable Parquet file", exc, writer) from None


def parquet_file(path, writer: str):
    """pyarrow.parquet.ParquetFile of a Parquet file this project wrote."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return pq.ParquetFile(path)
    except (pa.ArrowInvalid, pa.ArrowIOError, OSError) as exc:
        if not Path(path).is_file():
            raise
        raise damaged(path, "a readable Parquet file", exc, writer) from None
