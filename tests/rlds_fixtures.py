"""Tiny RLDS datasets in the Open X-Embodiment `bridge` and `kuka` 0.1.0 feature layouts (names,
shapes, dtypes, kuka's zlib-compressed state fields), written with TFDS's own builder tools."""

import zlib

import numpy as np
import tensorflow as tf
import tensorflow_datasets as tfds


def _image(h, w, seed):
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([(x + seed * 40) % 256, (y + seed * 20) % 256, np.full_like(x, 90)], -1).astype(np.uint8)


def _zlib(values) -> bytes:
    return zlib.compress(np.asarray(values, np.float32).tobytes())


def state_at(episode, step, dim):
    return np.arange(dim, dtype=np.float32) * 0.1 + episode + 0.01 * step


def rlds_step_flags() -> dict:
    """The per-step fields every RLDS dataset carries besides observation and action."""
    return {"reward": tfds.features.Scalar(dtype=np.float32), "is_first": tfds.features.Scalar(dtype=np.bool_),
            "is_last": tfds.features.Scalar(dtype=np.bool_), "is_terminal": tfds.features.Scalar(dtype=np.bool_)}


class OxeBridge(tfds.core.GeneratorBasedBuilder, skip_registration=True):
    VERSION = tfds.core.Version("0.1.0")
    STEPS = 4

    def _info(self):
        return tfds.core.DatasetInfo(builder=self, features=tfds.features.FeaturesDict({"steps": tfds.features.Dataset({
            "observation": tfds.features.FeaturesDict({
                "image": tfds.features.Image(shape=(480, 640, 3), encoding_format="jpeg"),
                "state": tfds.features.Tensor(shape=(7,), dtype=np.float32),
                "natural_language_instruction": tfds.features.Tensor(shape=(), dtype=tf.string),
                "natural_language_embedding": tfds.features.Tensor(shape=(512,), dtype=np.float32),
            }),
            "action": tfds.features.FeaturesDict({
                "world_vector": tfds.features.Tensor(shape=(3,), dtype=np.float32),
                "rotation_delta": tfds.features.Tensor(shape=(3,), dtype=np.float32),
                "open_gripper": tfds.features.Tensor(shape=(), dtype=np.bool_),
                "terminate_episode": tfds.features.Tensor(shape=(), dtype=np.float32),
            }),
            **rlds_step_flags(),
        })}))

    def _split_generators(self, dl_manager):
        return {"train": self._generate_examples(range(0, 6)), "test": self._generate_examples(range(6, 8))}

    def _generate_examples(self, ids):
        for e in ids:
            yield e, {"steps": [{
                "observation": {"image": _image(480, 640, e + t), "state": state_at(e, t, 7),
                                "natural_language_instruction": b"put the spoon in the pot",
                                "natural_language_embedding": np.zeros(512, np.float32)},
                "action": {"world_vector": np.full(3, 0.01 * t, np.float32), "rotation_delta": np.full(3, -0.02, np.float32),
                           "open_gripper": bool(t % 2), "terminate_episode": float(t == self.STEPS - 1)},
                "reward": 0.0, "is_first": t == 0, "is_last": t == self.STEPS - 1, "is_terminal": False,
            } for t in range(self.STEPS)]}


class OxeKuka(tfds.core.GeneratorBasedBuilder, skip_registration=True):
    VERSION = tfds.core.Version("0.1.0")
    STEPS = 4

    def _info(self):
        return tfds.core.DatasetInfo(builder=self, features=tfds.features.FeaturesDict({"steps": tfds.features.Dataset({
            "observation": tfds.features.FeaturesDict({
                "image": tfds.features.Image(shape=(512, 640, 3), encoding_format="jpeg"),
                "clip_function_input/base_pose_tool_reached": tfds.features.Tensor(shape=(), dtype=tf.string),
                "gripper_closed": tfds.features.Tensor(shape=(), dtype=tf.string),
                "natural_language_instruction": tfds.features.Tensor(shape=(), dtype=tf.string),
            }),
            "action": tfds.features.FeaturesDict({
                "world_vector": tfds.features.Tensor(shape=(3,), dtype=np.float32),
                "rotation_delta": tfds.features.Tensor(shape=(3,), dtype=np.float32),
                "gripper_closedness_action": tfds.features.Tensor(shape=(1,), dtype=np.float32),
                "base_displacement_vector": tfds.features.Tensor(shape=(2,), dtype=np.float32),
                "base_displacement_vertical_rotation": tfds.features.Tensor(shape=(1,), dtype=np.float32),
                "terminate_episode": tfds.features.Tensor(shape=(3,), dtype=np.int32),
            }),
            **rlds_step_flags(),
        })}))

    def _split_generators(self, dl_manager):
        return {"train": self._generate_examples(range(8))}

    def _generate_examples(self, ids):
        for e in ids:
            yield e, {"steps": [{
                "observation": {"image": _image(512, 640, e + t),
                                "clip_function_input/base_pose_tool_reached": _zlib(state_at(e, t, 7)),
                                "gripper_closed": _zlib([float(t >= 2)]),
                                "natural_language_instruction": b"pick anything"},
                "action": {"world_vector": np.full(3, 0.01 * t, np.float32), "rotation_delta": np.full(3, 0.03, np.float32),
                           "gripper_closedness_action": np.array([float(t >= 1)], np.float32),
                           "base_displacement_vector": np.full(2, 9.0, np.float32),
                           "base_displacement_vertical_rotation": np.full(1, 9.0, np.float32),
                           "terminate_episode": np.array([0, 1, 0], np.int32)},
                "reward": 0.0, "is_first": t == 0, "is_last": t == self.STEPS - 1, "is_terminal": False,
            } for t in range(self.STEPS)]}


class Unknown(tfds.core.GeneratorBasedBuilder, skip_registration=True):
    VERSION = tfds.core.Version("1.0.0")

    def _info(self):
        return tfds.core.DatasetInfo(builder=self, features=tfds.features.FeaturesDict({"steps": tfds.features.Dataset({
            "obs": tfds.features.Tensor(shape=(3,), dtype=np.float32)})}))

    def _split_generators(self, dl_manager):
        return {"train": self._generate_examples()}

    def _generate_examples(self):
        for i in range(2):
            yield i, {"steps": [{"obs": np.zeros(3, np.float32)}]}


def build(builder_cls, data_dir, shards: int | None = None) -> str:
    """Prepare the dataset under data_dir; `shards` TFRecord shards per split (TFDS picks by size if None)."""
    builder = builder_cls(data_dir=str(data_dir))
    builder.download_and_prepare(download_config=tfds.download.DownloadConfig(num_shards=shards))
    return builder.data_dir
