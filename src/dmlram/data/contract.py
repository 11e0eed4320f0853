"""The steps table: the contract between a source and every later stage.

`data/raw/<D>/` holds the steps as Parquet parts, `part-00000.parquet`, `part-00001.parquet`, ...
(one per block of sim episodes or per TFDS shard), each sorted by (episode, step) with the
columns of `steps_schema` and bounded row groups; read in name order they are the whole table,
sorted by (episode, step). `meta.json` beside them is the dataset's description (`meta`) and the
index: `parts` (file, first_row, rows, episodes) and, per episode, its part and row offset.
Episode ids are the source's own episode order (sim: the episode's seed index; RLDS: its
position in the configured splits), so they stay the same whichever episodes were dropped and
whichever part was written first. Each part is written atomically by one task and carries the
fingerprint of what made it, so a killed fetch resumes by skipping the parts that validate;
meta.json is written last, and nothing reads a directory without it.
"""

from __future__ import annotations

import io
import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from dmlram.core import layout
from dmlram.core.arrow import from_fixed_list, to_fixed_list
from dmlram.core.atomic import atomic_path, write_json
from dmlram.core.errors import ContractError
from dmlram.core.readers import parquet_file, read_json

META_KEY = b"dmlram.meta"
COLUMNS = ("episode", "step", "image", "state", "action", "instruction", "source_split")
# The gripper action dimension is a command, 1 open and 0 closed (the Bridge convention): a
# predicted value at or above the threshold opens it, as the rollouts play it and evaluate scores it.
GRIPPER = "gripper"
GRIPPER_THRESHOLD = 0.5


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
    instruction: str | list[str] = ""  # the task in words: one for the episode, or one per step where it varies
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
    if not isinstance(ep.instruction, str) and len(ep.instruction) != n:
        return f"{len(ep.instruction)} per-step instructions for {n} steps"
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


PART_GLOB = "part-*.parquet"
PART_META_KEY = b"dmlram.part"
ROW_GROUP_ROWS = 4096  # bounded row groups: a reader never holds more than this many images of a part


def part_name(index: int) -> str:
    return f"part-{index:05d}.parquet"


def write_part(out_dir: str | Path, index: int, meta: dict, episodes: Iterable[tuple[int, Episode]], *,
               on_bad: str = "drop", fingerprint: str = "") -> dict:
    """Validate `(episode id, Episode)` pairs and write them as part `index`, atomically.

    Returns the part's summary (also stored in its Parquet metadata, so a resumed fetch can skip
    it): kept episodes with their steps, dropped ones with their reason, rows. Bad episodes are
    dropped (on_bad='drop') or stop the stage (on_bad='fail'). A part may keep no episode."""
    out_dir = Path(out_dir)
    state_dim, action_dim = len(meta["state_names"]), len(meta["action_names"])
    schema = steps_schema(state_dim, action_dim)
    image_shape = tuple(meta["image_shape"]) if meta.get("image_shape") else None
    kept, dropped, rows = [], [], 0
    with atomic_path(out_dir / part_name(index)) as tmp:
        with pq.ParquetWriter(tmp, schema, compression="zstd") as writer:
            for episode_id, ep in episodes:
                source_id = ep.source_id or str(episode_id)
                problem = episode_problem(ep, state_dim, action_dim, image_shape)
                if problem:
                    if on_bad == "fail":
                        raise ContractError(f"{meta['dataset']}: episode {source_id}: {problem} "
                                            "(set data.on_bad_episode: drop to skip such episodes)")
                    dropped.append({"source_id": source_id, "reason": problem})
                    continue
                if image_shape is None:
                    image_shape = decode_image(ep.images[0]).shape
                n = len(ep.images)
                writer.write_table(_episode_table(episode_id, ep, schema), row_group_size=ROW_GROUP_ROWS)
                kept.append({"episode": int(episode_id), "source_id": source_id, "steps": n,
                             "source_split": ep.source_split, "instruction": step_instructions(ep)[0], **ep.info})
                rows += n
            summary = {"part": index, "file": part_name(index), "fingerprint": fingerprint, "rows": rows,
                       "image_shape": list(image_shape) if image_shape else None, "kept": kept, "dropped": dropped}
            writer.add_key_value_metadata({PART_META_KEY: json.dumps(summary)})
    return summary


def step_instructions(ep: Episode) -> list[str]:
    """The instruction at each step (an episode's one instruction repeated)."""
    return [ep.instruction] * len(ep.images) if isinstance(ep.instruction, str) else list(ep.instruction)


def instructions_summary(episode_info: list[dict]) -> dict:
    """What a dataset's meta says of its language: how many episodes carry an instruction and how
    many distinct ones (each episode's first step's); the language models need two or more."""
    said = [e.get("instruction", "") for e in episode_info]
    with_text = [t for t in said if t.strip()]
    return {"episodes_with_instruction": len(with_text), "distinct": len(set(with_text)),
            "note": ("no episode carries an instruction: the language models are skipped" if not with_text else
                     "one instruction for every episode: it tells nothing apart, the language models are skipped"
                     if len(set(with_text)) < 2 else "instructions vary by episode")}


def _episode_table(episode_id: int, ep: Episode, schema: pa.Schema) -> pa.Table:
    n = len(ep.images)
    return pa.table(
        {
            "episode": pa.array(np.full(n, episode_id, np.int32)),
            "step": pa.array(np.arange(n, dtype=np.int32)),
            "image": pa.array(ep.images, pa.binary()),
            "state": to_fixed_list(ep.state, np.float32),
            "action": to_fixed_list(ep.action, np.float32),
            "instruction": pa.array(step_instructions(ep), pa.string()),
            "source_split": pa.array([ep.source_split] * n, pa.string()),
        },
        schema=schema,
    )


def finished_part(out_dir: str | Path, index: int, fingerprint: str) -> dict | None:
    """The summary of part `index` if it is complete and was made by `fingerprint`, else None
    (missing, unreadable, from other params or code, or its rows disagree with its summary)."""
    path = Path(out_dir) / part_name(index)
    if not path.is_file():
        return None
    try:
        pf = pq.ParquetFile(path)
        summary = file_metadata(pf, PART_META_KEY)
    except Exception:
        return None
    if not summary or summary.get("fingerprint") != fingerprint or pf.metadata.num_rows != summary["rows"]:
        return None
    return summary


def finish_parts(out_dir: str | Path, meta: dict, summaries: list[dict]) -> dict:
    """Write meta.json, the dataset's index, once every part is written; remove parts (and a
    single-file steps.parquet of older versions) that are not in `summaries`. Returns the meta."""
    out_dir = Path(out_dir)
    summaries = sorted(summaries, key=lambda s: s["part"])
    kept = [e for s in summaries for e in s["kept"]]
    dropped = [d for s in summaries for d in s["dropped"]]
    if not kept:
        for s in summaries:
            (out_dir / s["file"]).unlink(missing_ok=True)
        raise ContractError(f"{meta['dataset']}: no usable episode"
                            + (f" ({len(dropped)} dropped, first: {dropped[0]['reason']})" if dropped else ""))
    ids = [e["episode"] for e in kept]
    if any(b <= a for a, b in zip(ids, ids[1:])):
        raise ContractError(f"{meta['dataset']}: episode ids are not increasing across parts; the source's part plan is wrong")
    parts, episode_info, row = [], [], 0
    for s in summaries:
        if not s["rows"]:  # every episode of this part was dropped: no file for it
            (out_dir / s["file"]).unlink(missing_ok=True)
            continue
        parts.append({"file": s["file"], "first_row": row, "rows": s["rows"],
                      "episodes": [s["kept"][0]["episode"], s["kept"][-1]["episode"]]})
        for e in s["kept"]:
            episode_info.append({**e, "part": s["file"], "offset": row})
            row += e["steps"]
    listed = {p["file"] for p in parts}
    for stale in out_dir.glob(PART_GLOB):
        if stale.name not in listed:
            stale.unlink()
    (out_dir / layout.OLD_STEPS_FILE).unlink(missing_ok=True)
    shape = meta.get("image_shape") or next(s["image_shape"] for s in summaries if s["image_shape"])
    full = {**meta, "image_shape": list(shape), "episodes": len(kept), "steps": row, "dropped": dropped,
            "instructions": instructions_summary(episode_info), "parts": parts, "episode_info": episode_info}
    write_json(out_dir / layout.INDEX_FILE, full)
    return full


def file_metadata(path_or_file, key: bytes) -> dict | None:
    """A JSON entry of a Parquet file's key-value metadata (where ParquetWriter puts it)."""
    pf = path_or_file if isinstance(path_or_file, pq.ParquetFile) else parquet_file(path_or_file, "its stage")
    raw = (pf.metadata.metadata or {}).get(key) or (pf.schema_arrow.metadata or {}).get(key)
    return json.loads(raw) if raw is not None else None


def _missing(path: Path, what: str) -> ContractError:
    return ContractError(f"{path}: {what}; re-create it with `dvc repro` (the fetch stage writes it)")


def read_index(raw_dir: str | Path) -> dict:
    """meta.json of a raw dataset directory, without opening its parts."""
    raw_dir = Path(raw_dir)
    path = raw_dir / layout.INDEX_FILE
    if not path.is_file():
        if (raw_dir / layout.OLD_STEPS_FILE).is_file():
            raise _missing(path, "not found (this is the single-file layout of an older version)")
        raise _missing(path, "not found")
    meta = read_json(path, "the fetch stage")
    if "parts" not in meta:
        raise _missing(path, "has no `parts` index (written by an older version)")
    return meta


def part_paths(raw_dir: str | Path, meta: dict | None = None) -> list[Path]:
    meta = meta if meta is not None else read_index(raw_dir)
    return [Path(raw_dir) / p["file"] for p in meta["parts"]]


def read_meta(raw_dir: str | Path) -> dict:
    """Validate a raw dataset directory: its index, every part's schema and row count, and the
    (episode, step) order across parts; return its meta."""
    raw_dir = Path(raw_dir)
    meta = read_index(raw_dir)
    expected = steps_schema(len(meta["state_names"]), len(meta["action_names"]))
    episodes, steps = [], []
    for entry, path in zip(meta["parts"], part_paths(raw_dir, meta)):
        if not path.is_file():
            raise _missing(path, "not found (listed in meta.json)")
        try:
            pf = pq.ParquetFile(path)
        except Exception as exc:
            raise _missing(path, f"not a readable Parquet file ({type(exc).__name__}: {exc})") from None
        _check_schema(path, pf.schema_arrow, expected)
        if pf.metadata.num_rows != entry["rows"]:
            raise _missing(path, f"holds {pf.metadata.num_rows} rows but meta.json says {entry['rows']}")
        order = pf.read(columns=["episode", "step"])
        episodes.append(order["episode"].to_numpy())
        steps.append(order["step"].to_numpy())
    ep = np.concatenate(episodes) if episodes else np.zeros(0, np.int32)
    st = np.concatenate(steps) if steps else np.zeros(0, np.int32)
    if len(ep) == 0:
        raise _missing(raw_dir, "holds no steps (an empty dataset)")
    if len(ep) != meta["steps"]:
        raise _missing(raw_dir, f"holds {len(ep)} rows but meta.json says {meta['steps']}")
    starts = np.r_[True, ep[1:] != ep[:-1]]
    expected_step = np.arange(len(st)) - np.maximum.accumulate(np.where(starts, np.arange(len(st)), 0))
    if np.any(np.diff(ep) < 0) or np.any(st != expected_step):
        raise _missing(raw_dir, "rows are not sorted by (episode, step) with contiguous steps from 0")
    return meta


def _check_schema(path: Path, schema: pa.Schema, expected: pa.Schema) -> None:
    absent = [c for c in COLUMNS if c not in schema.names]
    if absent:
        raise _missing(path, f"missing column(s) {absent}")
    for name in COLUMNS:
        got, want = schema.field(name).type, expected.field(name).type
        if pa.types.is_fixed_size_list(want) and pa.types.is_fixed_size_list(got) and got.value_type == want.value_type:
            if got.list_size != want.list_size:
                raise _missing(path, f"column {name!r} holds vectors of length {got.list_size}, but its metadata "
                                     f"names {want.list_size} {name} dimensions")
        elif got != want:
            raise _missing(path, f"column {name!r} has type {got}, expected {want}")


def read_part(path: Path, columns: list[str]) -> pa.Table:
    """`columns` of one steps part, its state and action (if read) checked finite."""
    table = pq.read_table(path, columns=columns)
    for name in ("state", "action"):
        if name in columns and not np.isfinite(vectors(table, name)).all():
            raise _missing(path, f"column {name!r} holds NaN or inf")
    return table


def read_steps(raw_dir: str | Path, columns: list[str] | None = None) -> tuple[pa.Table, dict]:
    """Read validated columns of every part (all but images by default) and the meta."""
    meta = read_meta(raw_dir)
    cols = columns if columns is not None else [c for c in COLUMNS if c != "image"]
    return pa.concat_tables([read_part(p, cols) for p in part_paths(raw_dir, meta)]), meta


def vectors(table: pa.Table, column: str) -> np.ndarray:
    """A fixed-size-list column as an (N, dim) float32 array."""
    return from_fixed_list(table[column]).astype(np.float32)


def take_images(raw_dir: str | Path, rows) -> dict[int, bytes]:
    """The encoded images of some global row numbers, reading only the parts that hold them."""
    meta = read_index(raw_dir)
    rows = np.unique(np.asarray(rows, np.int64))
    out: dict[int, bytes] = {}
    for entry, path in zip(meta["parts"], part_paths(raw_dir, meta)):
        lo, hi = entry["first_row"], entry["first_row"] + entry["rows"]
        local = rows[(rows >= lo) & (rows < hi)]
        if len(local):
            taken = pq.read_table(path, columns=["image"]).take(local - lo)["image"].to_pylist()
            out.update(zip(local.tolist(), taken))
    missing = [int(r) for r in rows if int(r) not in out]
    if missing:
        raise _missing(Path(raw_dir), f"has no row(s) {missing[:5]} ({meta['steps']} rows in all)")
    return out
