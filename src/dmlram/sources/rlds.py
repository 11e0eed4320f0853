"""RLDS datasets read with TFDS: Berkeley `bridge_dataset` 1.0.0 and Open X-Embodiment `bridge`
and `kuka` 0.1.0, from a local folder or a `gs://` path, streamed one episode at a time.

Each layout maps its features onto the steps contract with named dimensions:
  bridge_dataset: image_0..3 (data.<D>.camera), state[7], action[7], language_instruction
  oxe_bridge:     image (480x640), state[7]; action = world_vector[3] + rotation_delta[3] + open_gripper
  oxe_kuka:       image (512x640); state = clip_function_input/base_pose_tool_reached[7] + gripper_closed[1]
                  (zlib-compressed float32 bytes); action = world_vector[3] + rotation_delta[3] +
                  gripper_closedness_action[1] (base displacement and terminate_episode are not arm actions)
Every layout reads the step's instruction into the contract's `instruction` (per step where it
varies within an episode): bridge_dataset's `language_instruction` (its 4 tasks in the slice the
tests use), OXE bridge's and kuka's `observation/natural_language_instruction` (kuka's is one
phrase for every episode, "pick anything": the language models skip it, and the tables say so).
Images are made square at `image_size` by `resize`: `pad` letterboxes the whole frame (black
bars, nothing lost), `crop` takes the central square (fills the frame, loses the sides).
"""

from __future__ import annotations

import logging
import os
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from dmlram.core.errors import SourceError
from dmlram.data.contract import Episode, encode_image
from dmlram.sources.source import Source

log = logging.getLogger(__name__)
EE_STATE = ["ee_x", "ee_y", "ee_z", "ee_roll", "ee_pitch", "ee_yaw", "gripper"]
EE_ACTION = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]


def _floats(value) -> np.ndarray:
    """A float vector stored either as numbers or as zlib-compressed float32 bytes."""
    if isinstance(value, (bytes, np.bytes_)):
        return np.frombuffer(zlib.decompress(bytes(value)), dtype=np.float32)
    return np.asarray(value, dtype=np.float32).reshape(-1)


@dataclass(frozen=True)
class Layout:
    name: str
    cameras: tuple[str, ...]
    default_camera: str
    state_names: list[str]
    action_names: list[str]
    state: Callable[[dict], np.ndarray]
    action: Callable[[dict], np.ndarray]
    instruction_key: str
    required: tuple[str, ...]  # step feature paths whose presence identifies the layout

    def matches(self, keys: set[str]) -> bool:
        return all(k in keys for k in self.required)


LAYOUTS = {
    "bridge_dataset": Layout(
        "bridge_dataset", ("image_0", "image_1", "image_2", "image_3"), "image_0", EE_STATE, EE_ACTION,
        state=lambda s: _floats(s["observation"]["state"]),
        action=lambda s: _floats(s["action"]),
        instruction_key="language_instruction",
        required=("observation/image_0", "observation/state", "action", "language_instruction"),
    ),
    "oxe_bridge": Layout(
        "oxe_bridge", ("image",), "image", EE_STATE, ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "open_gripper"],
        state=lambda s: _floats(s["observation"]["state"]),
        action=lambda s: np.concatenate([_floats(s["action"]["world_vector"]), _floats(s["action"]["rotation_delta"]),
                                         np.asarray([float(s["action"]["open_gripper"])], np.float32)]),
        instruction_key="observation/natural_language_instruction",
        required=("observation/image", "observation/state", "action/world_vector", "action/open_gripper"),
    ),
    "oxe_kuka": Layout(
        "oxe_kuka", ("image",), "image",
        ["tool_x", "tool_y", "tool_z", "tool_qx", "tool_qy", "tool_qz", "tool_qw", "gripper_closed"],
        ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper_closedness"],
        state=lambda s: np.concatenate([_floats(s["observation"]["clip_function_input/base_pose_tool_reached"]),
                                        _floats(s["observation"]["gripper_closed"])]),
        action=lambda s: np.concatenate([_floats(s["action"]["world_vector"]), _floats(s["action"]["rotation_delta"]),
                                         _floats(s["action"]["gripper_closedness_action"])]),
        instruction_key="observation/natural_language_instruction",
        required=("observation/image", "observation/clip_function_input/base_pose_tool_reached",
                  "observation/gripper_closed", "action/gripper_closedness_action"),
    ),
}


def _feature_paths(features, prefix: str = "") -> set[str]:
    """'observation/image_0'-style paths of a step's FeaturesDict (nested dicts flattened)."""
    import tensorflow_datasets as tfds

    paths = set()
    for key, feat in features.items():
        path = f"{prefix}{key}"
        paths.add(path)
        if isinstance(feat, tfds.features.FeaturesDict):
            paths |= _feature_paths(feat, path + "/")
    return paths


def _text(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value or "")


def _get(step: dict, path: str):
    node = step
    parts = path.split("/")
    i = 0
    while i < len(parts):  # keys may themselves hold '/', as kuka's 'clip_function_input/...'
        for j in range(len(parts), i, -1):
            key = "/".join(parts[i:j])
            if isinstance(node, dict) and key in node:
                node, i = node[key], j
                break
        else:
            return None
    return node


def square(rgb: np.ndarray, size: int | None, mode: str) -> np.ndarray:
    if size is None:
        return rgb
    img = Image.fromarray(rgb)
    w, h = img.size
    if mode == "crop":
        side = min(w, h)
        img = img.crop(((w - side) // 2, (h - side) // 2, (w - side) // 2 + side, (h - side) // 2 + side))
    elif w != h:
        side = max(w, h)
        canvas = Image.new("RGB", (side, side))
        canvas.paste(img, ((side - w) // 2, (side - h) // 2))
        img = canvas
    return np.asarray(img.resize((size, size), Image.BILINEAR))


def _open_builder(name: str, cfg):
    path = cfg.path
    if not path.startswith("gs://"):
        folder = Path(path)
        if not folder.is_dir():
            raise SourceError(f"data.{name}.path: folder {path} not found; give the dataset's version folder "
                              "(the one holding dataset_info.json), e.g. .../bridge_dataset/1.0.0")
        if not (folder / "dataset_info.json").is_file():
            raise SourceError(f"data.{name}.path: {path} is not a TFDS dataset folder (no dataset_info.json); "
                              "point it at the version folder, e.g. .../bridge_dataset/1.0.0")
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    import tensorflow_datasets as tfds

    try:
        return tfds.builder_from_directory(path)
    except Exception as exc:
        raise SourceError(f"data.{name}.path: TFDS cannot open {path} ({type(exc).__name__}: {str(exc)[:200]})") from None


def detect_layout(name: str, cfg, step_features) -> Layout:
    keys = _feature_paths(step_features)
    if cfg.layout != "auto":
        layout = LAYOUTS[cfg.layout]
        missing = [k for k in layout.required if k not in keys]
        if missing:
            raise SourceError(f"data.{name}.layout={cfg.layout}: the dataset lacks {missing}; its step features are "
                              f"{sorted(keys)[:12]}; set layout to auto or to the matching one of {list(LAYOUTS)}")
        return layout
    for layout in LAYOUTS.values():
        if layout.matches(keys):
            return layout
    raise SourceError(f"data.{name}: the dataset's features match no known layout ({', '.join(LAYOUTS)}); "
                      f"its step features are {sorted(keys)[:12]}")


def open_rlds(name: str, cfg) -> Source:
    builder = _open_builder(name, cfg)
    step_features = builder.info.features["steps"].feature
    layout = detect_layout(name, cfg, step_features)
    camera = cfg.camera or layout.default_camera
    keys = _feature_paths(step_features)
    if f"observation/{camera}" not in keys:
        raise SourceError(f"data.{name}.camera={camera}: the dataset has no such camera; it has "
                          f"{[c for c in layout.cameras if f'observation/{c}' in keys]}")
    splits = builder.info.splits
    counts = {}
    for split in cfg.splits:
        if split not in splits:
            raise SourceError(f"data.{name}.splits: {split!r} is not a split of {cfg.path}; it has {list(splits)}")
        available = splits[split].num_examples
        if cfg.max_episodes > available:
            log.warning("%s: max_episodes=%d is more than split %s holds (%d); reading all %d",
                        name, cfg.max_episodes, split, available, available)
        counts[split] = min(cfg.max_episodes, available)
    shape = step_features["observation"][camera].shape
    out_shape = [cfg.image_size, cfg.image_size, 3] if cfg.image_size else list(shape)
    meta = {
        "dataset": name, "source": "rlds", "layout": layout.name, "path": cfg.path,
        "builder": builder.info.name, "version": str(builder.info.version), "camera": camera,
        "state_names": layout.state_names, "action_names": layout.action_names,
        "image_shape": out_shape, "source_image_shape": list(shape), "resize": cfg.resize if cfg.image_size else "none",
        "image_format": "JPEG", "control_hz": {"bridge_dataset": 5, "oxe_bridge": 5, "oxe_kuka": 10}[layout.name],
        "splits": counts,
    }
    parts = shard_plan(splits, counts)

    def part_episodes(part: dict) -> Iterator[tuple[int, Episode]]:
        return _shard_episodes(name, cfg, builder, layout, camera, part)

    return Source(meta, sum(counts.values()), parts, part_episodes)


def shard_plan(splits, counts: dict) -> list[dict]:
    """One part per TFDS shard holding any of the first `counts[split]` episodes of each split,
    as LeRobot's and Octo's converters read them (`split[{k}shard]`); episode ids number the
    episodes of all splits in order, so a part's ids are known before it is read."""
    parts, first_id = [], 0
    for split, n in counts.items():
        info = splits[split]
        lengths = list(info.shard_lengths) or [info.num_examples]
        files = list(getattr(info, "filenames", []) or [])
        left, split_first_id = n, first_id
        for shard, length in enumerate(lengths):
            if left <= 0:
                break
            if length == 0:  # TFDS may leave a shard of a small split empty
                continue
            take = min(length, left)
            parts.append({"index": len(parts), "split": split, "shard": shard, "shards": len(lengths), "take": take,
                          "first_id": first_id, "split_first_id": split_first_id,
                          "file": files[shard] if shard < len(files) else f"shard {shard}"})
            first_id += take
            left -= take
    return parts


def _shard_episodes(name, cfg, builder, layout: Layout, camera: str, part: dict) -> Iterator[tuple[int, Episode]]:
    import tensorflow as tf
    import tensorflow_datasets as tfds

    split = part["split"]
    instruction = f"{split}[{part['shard']}shard]" if part["shards"] > 1 else split
    ds = builder.as_dataset(split=instruction, shuffle_files=False).take(part["take"])
    it = iter(tfds.as_numpy(ds))
    index = 0
    while True:
        try:
            episode = next(it)
            steps = list(episode["steps"])
        except StopIteration:
            break
        except (tf.errors.DataLossError, tf.errors.InvalidArgumentError, tf.errors.OutOfRangeError) as exc:
            raise SourceError(f"data.{name}: shard {part['file']} (split {split}) of {cfg.path} is truncated or corrupt "
                              f"near episode {index} of that shard ({type(exc).__name__}); re-download that shard") from None
        images, states, actions = [], [], []
        for step in steps:
            rgb = np.asarray(_get(step, f"observation/{camera}"))
            images.append(encode_image(square(rgb, cfg.image_size, cfg.resize)))
            states.append(layout.state(step))
            actions.append(layout.action(step))
        said = [_text(_get(step, layout.instruction_key)) for step in steps]  # per step: a dataset may vary it
        meta = episode.get("episode_metadata", {})
        source_id = meta.get("file_path", b"") if isinstance(meta, dict) else b""
        source_id = source_id.decode() if isinstance(source_id, bytes) else str(source_id)
        where = f"{split}/{part['first_id'] - part['split_first_id'] + index}"
        yield part["first_id"] + index, Episode(
            images=images,
            state=np.stack(states) if states else np.zeros((0, len(layout.state_names)), np.float32),
            action=np.stack(actions) if actions else np.zeros((0, len(layout.action_names)), np.float32),
            instruction=said[0] if said and len(set(said)) == 1 else said if said else "",
            source_split=split,
            source_id=where + (f" ({source_id})" if source_id else ""),
        )
        index += 1
