"""The features of one backbone: `data/features/<D>/<B>/`.

One part per steps part, with the same file name (`part-00000.parquet`, ...): columns
`episode`, `step` (the frame's key) and `embedding` (fixed-size list of float32, or float16
with `image.feature_dtype: float16`, which halves disk and memory; readers always get float32).
Every part's metadata (key `dmlram.features`) and `meta.json` say which weights, input size,
precision and hardware were really used: deterministic facts only (how fast it ran goes to the
stage's timing file), so an identical re-run gives identical files. Readers join features to
windows by (episode, step), checked, never by position alone. Written by dmlram.features.embedder;
read without torch, so the stages that only read features do not pay for importing it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dmlram.core import layout
from dmlram.core.arrow import from_fixed_list, to_fixed_list
from dmlram.core.errors import ContractError
from dmlram.core.readers import read_json, read_table
from dmlram.data.contract import file_metadata
from dmlram.data.parts import PartCache

META_KEY = b"dmlram.features"
# the features metadata names torch dtypes; params and labels name precisions
PRECISIONS = {"float32": "fp32", "bfloat16": "bf16"}
STORAGE = {"float32": np.float32, "float16": np.float16}  # image.feature_dtype


def features_schema(dim: int, feature_dtype: str) -> pa.Schema:
    value = pa.float16() if feature_dtype == "float16" else pa.float32()
    return pa.schema([("episode", pa.int32()), ("step", pa.int32()), ("embedding", pa.list_(value, dim))])


def features_table(episode: np.ndarray, step: np.ndarray, embedding: np.ndarray, feature_dtype: str) -> pa.Table:
    schema = features_schema(embedding.shape[1], feature_dtype)
    return pa.table({"episode": pa.array(episode, pa.int32()), "step": pa.array(step, pa.int32()),
                     "embedding": to_fixed_list(embedding, STORAGE[feature_dtype])}, schema=schema)


def _missing(path: Path, what: str) -> ContractError:
    return ContractError(f"{path}: {what}; run `dvc repro` (the featurize stage writes it)")


def _read_parts(folder: Path, columns: list[str] | None) -> tuple[dict, list[tuple[Path, pa.Table]]]:
    """meta.json and `columns` of every part it lists, each checked: present, written by
    featurize, as many rows as the index says."""
    meta_path = folder / layout.INDEX_FILE
    if not meta_path.is_file():
        raise _missing(meta_path, "not found")
    index = read_json(meta_path, "the featurize stage")
    if not index["parts"]:
        raise _missing(folder, "holds no parts")
    parts = []
    for part in index["parts"]:
        path = folder / part["file"]
        if not path.is_file():
            raise _missing(path, "not found (listed in meta.json)")
        if file_metadata(path, META_KEY) is None:
            raise _missing(path, "has no featurize metadata")
        table = read_table(path, "the featurize stage", columns=columns)
        if table.num_rows != part["rows"]:
            raise _missing(path, f"holds {table.num_rows} rows but meta.json says {part['rows']}")
        parts.append((path, table))
    return index, parts


def _keys(table: pa.Table) -> np.ndarray:
    return np.stack([table["episode"].to_numpy(), table["step"].to_numpy()], axis=1)


def read_features(folder, keep_dtype: bool = False) -> tuple[np.ndarray, dict, np.ndarray]:
    """(embeddings (N, dim), the featurize metadata, keys (N, 2) = episode, step). Embeddings are
    float32, or as stored with `keep_dtype` (float16 stays float16: half the memory; the models
    cast each batch)."""
    index, parts = _read_parts(Path(folder), None)
    embeddings = [from_fixed_list(table["embedding"]) for _, table in parts]
    if not keep_dtype:
        embeddings = [values.astype(np.float32, copy=False) for values in embeddings]
    return np.concatenate(embeddings), index["info"], np.concatenate([_keys(table) for _, table in parts])


class FrameStore:
    """The embeddings of a dataset's frames by global frame row, read from the features parts on
    demand and held in a bounded cache of parts (parts.PartCache), so a model that trains or
    predicts over windows holds at most `cache_parts` parts' embeddings, not the dataset's.
    Checked against the windows (a windows.WindowStore, or windows held in memory) on opening,
    a part at a time: the frame each window ends on must carry that window's (episode, step).
    Embeddings come as stored (float32 or float16)."""

    def __init__(self, folder, windows, cache_parts: int):
        folder = Path(folder)
        index, parts = _read_parts(folder, ["episode", "step"])  # the keys only: the join is checked here
        self.info, paths = index["info"], [path for path, _ in parts]
        keys = [_keys(table) for _, table in parts]
        field = pq.read_schema(paths[0]).field("embedding").type
        self.dim, self.dtype = field.list_size, np.dtype(field.value_type.to_pandas_dtype())
        self.parts = PartCache([len(k) for k in keys], lambda k: {"embedding": from_fixed_list(
            read_table(paths[k], "the featurize stage", columns=["embedding"])["embedding"])}, cache_parts)
        _check_aligned(folder, np.concatenate(keys), windows)

    def __len__(self) -> int:
        return len(self.parts)

    @property
    def reads(self) -> int:
        return self.parts.reads

    def part_of(self, rows: np.ndarray) -> np.ndarray:
        return self.parts.part_of(rows)

    def take(self, rows: np.ndarray) -> np.ndarray:
        """(len(rows), dim) embeddings of global frame rows, in the stored dtype."""
        return self.parts.take(rows)["embedding"]


def _check_aligned(folder: Path, keys: np.ndarray, windows) -> None:
    """The frame each window ends on carries that window's (episode, step), checked a window
    part at a time (`windows.chunks`: a WindowStore, or windows held in memory)."""
    first = 0
    for chunk in windows.chunks(["episode", "step", "frame_rows"]):
        last = chunk["frame_rows"][:, -1]
        if len(last) and last.max() >= len(keys):
            raise _missing(folder, f"has {len(keys)} frames, the windows use {last.max() + 1}")
        bad = (keys[last, 0] != chunk["episode"]) | (keys[last, 1] != chunk["step"])
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise _missing(folder, f"frame {last[i]} is (episode {keys[last[i], 0]}, step {keys[last[i], 1]}) but "
                                   f"window {first + i} is (episode {chunk['episode'][i]}, step {chunk['step'][i]}): "
                                   "features and windows come from different fetches")
        first += len(last)


def embedded_with(info: dict) -> str:
    """How features were computed, for tables and figures: precision and hardware, e.g.
    'bf16 on Intel(R) Xeon(R) ... (amx)'. Hardware is an input: bf16 and fp32, or two CPUs,
    give slightly different embeddings and so slightly different metrics."""
    precision = PRECISIONS.get(info["precision"], info["precision"])
    return f"{precision} on {info.get('hardware', info['device'])}"
