"""The steps table: the contract between a source and every later stage.

`data/raw/<D>/steps.parquet` holds one row per step, sorted by (episode, step), with the
columns of `steps_schema`; its Parquet metadata and `meta.json` beside it carry the dataset's
description (`meta`). Writing validates every episode; reading validates the file.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from .arrow import from_fixed_list, to_fixed_list
from .atomic import atomic_path, write_json
from .errors import ContractError

META_KEY = b"dmlram.meta"
COLUMNS = ("episode", "step", "image", "state", "action", "instruction", "source_split")


def steps_schema(state_dim: int, action_dim: int) -> pa.Schema:
    return pa.schema(
        [
            ("episode", pa.int32()),
            ("step", pa.int32()),
            ("image", pa.binary()),
            ("state", pa.list_(pa.float32(), state_dim)),
            ("action", pa.list_(pa.float32(), action_dim)),
            ("instruction", pa.string()),
            ("source_split", pa.string()),
        ]
    )


@dataclass
class Episode:
    """One episode as a source yields it, before validation."""

    images: list[bytes]  # encoded JPEG/PNG, one per step
    state: np.ndarray  # (T, S)
    action: np.ndarray  # (T, A): the action taken at each step
    instruction: str = ""
    source_split: str = "train"
    source_id: str = ""  # the source's own name for it, kept in meta
    info: dict = field(default_factory=dict)  # e.g. {"success": True}


def decode_image(data: bytes) -> np.ndarray:
    """Encoded bytes to an HxWx3 uint8 array."""
    with Image.open(io.BytesIO(data)) as img:
        return np.asarray(img.convert("RGB"))


def encode_image(rgb: np.ndarray, fmt: str = "JPEG") -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8)).save(buf, format=fmt, quality=95)
    return buf.getvalue()


def episode_problem(ep: Episode, state_dim: int, action_dim: int, image_shape: tuple | None) -> str | None:
    """Why this episode breaks the contract, or None when it is fine."""
    n = len(ep.images)
    if n == 0:
        return "no steps"
    state, action = np.asarray(ep.state), np.asarray(ep.action)
    if state.ndim != 2 or state.shape != (n, state_dim):
        return f"state has shape {state.shape}, expected ({n}, {state_dim})"
    if action.ndim != 2 or action.shape != (n, action_dim):
        return f"action has shape {action.shape}, expected ({n}, {action_dim})"
    for name, arr in (("state", state), ("action", action)):
        bad = ~np.isfinite(arr.astype(np.float64))
        if bad.any():
            step = int(np.argwhere(bad)[0][0])
            return f"{name} has a non-finite value (NaN or inf) at step {step}"
    for step, data in enumerate(ep.images):
        try:
            shape = decode_image(data).shape
        except Exception as exc:  # PIL raises several kinds for bad bytes
            return f"image at step {step} cannot be decoded ({type(exc).__name__})"
        if image_shape is not None and tuple(shape) != tuple(image_shape):
            return f"image at step {step} is {shape}, the dataset's images are {tuple(image_shape)}"
    return None


class StepsWriter:
    """Validate episodes and stream them into steps.parquet; meta.json is written on close.

    Bad episodes are dropped with their reason (on_bad='drop') or stop the stage (on_bad='fail').
    Nothing is left at the final paths unless `close` completes.
    """

    def __init__(self, out_dir: str | Path, meta: dict, on_bad: str = "drop"):
        self.out_dir = Path(out_dir)
        self.meta = dict(meta)
        self.state_dim = len(meta["state_names"])
        self.action_dim = len(meta["action_names"])
        self.on_bad = on_bad
        self.schema = steps_schema(self.state_dim, self.action_dim)
        self.image_shape: tuple | None = tuple(meta["image_shape"]) if meta.get("image_shape") else None
        self.kept: list[dict] = []
        self.dropped: list[dict] = []
        self.steps = 0
        self._ctx = atomic_path(self.out_dir / "steps.parquet")
        self._tmp = self._ctx.__enter__()
        self._writer = pq.ParquetWriter(self._tmp, self.schema, compression="zstd")

    def add(self, ep: Episode) -> bool:
        problem = episode_problem(ep, self.state_dim, self.action_dim, self.image_shape)
        source_id = ep.source_id or str(len(self.kept) + len(self.dropped))
        if problem:
            if self.on_bad == "fail":
                raise ContractError(
                    f"{self.meta['dataset']}: episode {source_id}: {problem} "
                    "(set data.on_bad_episode: drop to skip such episodes)"
                )
            self.dropped.append({"source_id": source_id, "reason": problem})
            return False
        if self.image_shape is None:
            self.image_shape = decode_image(ep.images[0]).shape
        n = len(ep.images)
        index = len(self.kept)
        table = pa.table(
            {
                "episode": pa.array(np.full(n, index, np.int32)),
                "step": pa.array(np.arange(n, dtype=np.int32)),
                "image": pa.array(ep.images, pa.binary()),
                "state": to_fixed_list(ep.state, np.float32),
                "action": to_fixed_list(ep.action, np.float32),
                "instruction": pa.array([ep.instruction] * n, pa.string()),
                "source_split": pa.array([ep.source_split] * n, pa.string()),
            },
            schema=self.schema,
        )
        self._writer.write_table(table)
        self.kept.append({"episode": index, "source_id": source_id, "steps": n,
                          "source_split": ep.source_split, **ep.info})
        self.steps += n
        return True

    def close(self) -> dict:
        if not self.kept:
            self.abort()
            raise ContractError(
                f"{self.meta['dataset']}: no usable episode"
                + (f" ({len(self.dropped)} dropped, first: {self.dropped[0]['reason']})" if self.dropped else "")
            )
        meta = {
            **self.meta,
            "image_shape": list(self.image_shape),
            "episodes": len(self.kept),
            "steps": self.steps,
            "dropped": self.dropped,
            "episode_info": self.kept,
        }
        self._writer.add_key_value_metadata({META_KEY: json.dumps(meta)})
        self._writer.close()
        self._ctx.__exit__(None, None, None)
        write_json(self.out_dir / "meta.json", meta)
        return meta

    def abort(self) -> None:
        try:
            self._writer.close()
        finally:
            try:
                self._ctx.__exit__(ContractError, ContractError("aborted"), None)
            except ContractError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.abort()
        return False


def file_metadata(path_or_file, key: bytes) -> dict | None:
    """A JSON entry of a Parquet file's key-value metadata (where ParquetWriter puts it)."""
    pf = path_or_file if isinstance(path_or_file, pq.ParquetFile) else pq.ParquetFile(path_or_file)
    raw = (pf.metadata.metadata or {}).get(key) or (pf.schema_arrow.metadata or {}).get(key)
    return json.loads(raw) if raw is not None else None


def write_episodes(out_dir, meta: dict, episodes: Iterable[Episode], on_bad: str = "drop") -> dict:
    with StepsWriter(out_dir, meta, on_bad) as writer:
        for ep in episodes:
            writer.add(ep)
        return writer.close()


def _missing(path: Path, what: str) -> ContractError:
    return ContractError(f"{path}: {what}; re-create it with `dvc repro` (the fetch stage writes it)")


def read_meta(path: str | Path) -> dict:
    """Validate steps.parquet's schema, metadata and step order; return its metadata."""
    path = Path(path)
    if not path.is_file():
        raise _missing(path, "not found")
    try:
        pf = pq.ParquetFile(path)
    except Exception as exc:
        raise _missing(path, f"not a readable Parquet file ({type(exc).__name__}: {exc})") from None
    schema = pf.schema_arrow
    absent = [c for c in COLUMNS if c not in schema.names]
    if absent:
        raise _missing(path, f"missing column(s) {absent}")
    meta = file_metadata(pf, META_KEY)
    if meta is None:
        raise _missing(path, "has no dmlram metadata (not written by the fetch stage)")
    expected = steps_schema(len(meta["state_names"]), len(meta["action_names"]))
    for name in COLUMNS:
        got, want = schema.field(name).type, expected.field(name).type
        if pa.types.is_fixed_size_list(want) and pa.types.is_fixed_size_list(got) and got.value_type == want.value_type:
            if got.list_size != want.list_size:
                raise _missing(path, f"column {name!r} holds vectors of length {got.list_size}, but its metadata "
                                     f"names {want.list_size} {name} dimensions")
        elif got != want:
            raise _missing(path, f"column {name!r} has type {got}, expected {want}")
    order = pq.read_table(path, columns=["episode", "step"])
    ep = order["episode"].to_numpy()
    st = order["step"].to_numpy()
    if len(ep) == 0:
        raise _missing(path, "holds no steps (an empty dataset)")
    if len(ep) != meta["steps"]:
        raise _missing(path, f"holds {len(ep)} rows but its metadata says {meta['steps']}")
    starts = np.r_[True, ep[1:] != ep[:-1]]
    expected_step = np.arange(len(st)) - np.maximum.accumulate(np.where(starts, np.arange(len(st)), 0))
    if len(ep) and (np.any(np.diff(ep) < 0) or np.any(st != expected_step)):
        raise _missing(path, "rows are not sorted by (episode, step) with contiguous steps from 0")
    return meta


def read_steps(path: str | Path, columns: list[str] | None = None) -> tuple[pa.Table, dict]:
    """Read validated columns of steps.parquet (all but images by default) and its metadata."""
    meta = read_meta(path)
    cols = columns if columns is not None else [c for c in COLUMNS if c != "image"]
    table = pq.read_table(path, columns=cols)
    for name in ("state", "action"):
        if name in cols:
            arr = vectors(table, name)
            if not np.isfinite(arr).all():
                raise _missing(Path(path), f"column {name!r} holds NaN or inf")
    return table, meta


def vectors(table: pa.Table, column: str) -> np.ndarray:
    """A fixed-size-list column as an (N, dim) float32 array."""
    return from_fixed_list(table[column]).astype(np.float32)


def iter_images(path: str | Path, batch_size: int) -> Iterator[list[bytes]]:
    """Stream the image column in batches, in row order, without loading the file."""
    pf = pq.ParquetFile(path)
    for batch in pf.iter_batches(batch_size=batch_size, columns=["image"]):
        yield batch.column(0).to_pylist()
