import logging
import re
import shutil

import numpy as np
import pytest
import tensorflow_datasets as tfds

from dmlram.core.errors import SourceError
from dmlram.core.params import RldsData
from dmlram.data.contract import COLUMNS, decode_image, read_steps, vectors
from dmlram.sources.source import open_source

import rlds_fixtures as fx
from conftest import BRIDGE_SLICE, section
from memory import build_windows, write_episodes

# what a minimal `data.<D>` entry of params.yaml says for the keys a test does not care about
RLDS_KEYS = {"layout": "auto", "splits": ["train"], "max_episodes": 100, "camera": None, "image_size": None, "resize": "pad"}


def rlds(**cfg) -> RldsData:
    return RldsData(source="rlds", **{**RLDS_KEYS, **cfg})


def fetch(tmp_path, **cfg):
    cfg = rlds(**cfg)
    source = open_source("d", cfg)
    out = tmp_path / "raw"
    meta = write_episodes(out, source.meta, source.episodes())
    table, _ = read_steps(out, columns=list(COLUMNS))
    return table, meta


@pytest.fixture(scope="module")
def oxe(tmp_path_factory):
    root = tmp_path_factory.mktemp("tfds")
    return {name: fx.build(cls, root) for name, cls in
            (("bridge", fx.OxeBridge), ("kuka", fx.OxeKuka), ("unknown", fx.Unknown))}


def test_the_real_slice_in_the_repository_is_the_published_one():
    """Its files' sha256 are those tests/data/README.md lists (the Octo repository's)."""
    import hashlib

    listed = dict(re.findall(r"^- (\S+) ([0-9a-f]{64})$", (BRIDGE_SLICE.parents[2] / "README.md").read_text(), re.M))
    assert sorted(listed) == sorted(p.name for p in BRIDGE_SLICE.iterdir())
    for name, digest in listed.items():
        assert hashlib.sha256((BRIDGE_SLICE / name).read_bytes()).hexdigest() == digest, name


def test_real_bridge_slice_matches_tfds(tmp_path):
    table, meta = fetch(tmp_path, path=str(BRIDGE_SLICE), layout="auto", max_episodes=25)
    assert meta["layout"] == "bridge_dataset" and meta["episodes"] == 25 and meta["steps"] == 250
    assert meta["image_shape"] == [64, 64, 3]
    builder = tfds.builder_from_directory(str(BRIDGE_SLICE))
    first = next(iter(tfds.as_numpy(builder.as_dataset(split="train[:1]", shuffle_files=False))))
    steps = list(first["steps"])
    state, action = vectors(table, "state"), vectors(table, "action")
    assert np.array_equal(state[:10], np.stack([s["observation"]["state"] for s in steps]))
    assert np.array_equal(action[:10], np.stack([s["action"] for s in steps]))
    assert table["instruction"][0].as_py() == steps[0]["language_instruction"].decode()
    # the slice's 4 tasks, in the meta that tells the language models whether to run
    assert meta["instructions"]["episodes_with_instruction"] == 25 and meta["instructions"]["distinct"] >= 4
    diff = np.abs(decode_image(table["image"][3].as_py()).astype(int) - steps[3]["observation"]["image_0"].astype(int))
    assert diff.mean() < 3  # the same picture, re-encoded as JPEG
    windows = build_windows(*read_steps(tmp_path / "raw"), section("window", folds=3), seed=0)
    assert windows.norm["episodes_per_split"] == {"train": 16, "val": 4, "test": 5}


def test_oxe_bridge_fixture_goes_through_fetch_and_window(tmp_path, oxe):
    table, meta = fetch(tmp_path, path=oxe["bridge"], splits=["train", "test"], image_size=32, resize="pad")
    assert meta["layout"] == "oxe_bridge" and meta["episodes"] == 8 and meta["image_shape"] == [32, 32, 3]
    action = vectors(table, "action")
    assert action.shape[1] == 7 and set(np.unique(action[:, 6])) == {0.0, 1.0}  # open_gripper as 0/1
    assert np.allclose(action[:4, :3], np.array([[0.0], [0.01], [0.02], [0.03]]).repeat(3, 1))
    assert table["source_split"].to_pylist()[-1] == "test"
    img = decode_image(table["image"][0].as_py())
    assert img[:2].max() < 20 and img[14:18].mean() > 20  # letterboxed: black bars above, picture in the middle
    w = build_windows(*read_steps(tmp_path / "raw"), section("window", folds=2, val_fraction=0.2), seed=0)
    assert set(w.episode[w.split == "test"]) == {6, 7}  # the source's own test split stays test


def test_oxe_kuka_fixture_decodes_zlib_state(tmp_path, oxe):
    table, meta = fetch(tmp_path, path=oxe["kuka"], image_size=32, resize="crop")
    assert meta["layout"] == "oxe_kuka" and meta["state_names"][-1] == "gripper_closed"
    state, action = vectors(table, "state"), vectors(table, "action")
    assert state.shape[1] == 8 and action.shape[1] == 7
    step = table["step"].to_numpy()
    source_episode = np.round(state[:, 0] - 0.01 * step)  # TFDS stores episodes in its own order
    expected = np.stack([fx.state_at(e, t, 7) for e, t in zip(source_episode, step)])
    assert np.allclose(state[:, :7], expected, atol=1e-5)
    assert np.array_equal(state[:, 7], (step >= 2).astype(np.float32))
    assert not np.isin(9.0, action)  # base displacement is not part of the arm's action
    w = build_windows(*read_steps(tmp_path / "raw"), section("window", folds=2, val_fraction=0.2), seed=0)
    assert len(w) == 32


def test_bad_rlds_inputs_give_one_clear_line(tmp_path, oxe):
    cases = [
        (dict(path=str(tmp_path / "missing")), "folder .* not found"),
        (dict(path=str(tmp_path)), "is not a TFDS dataset folder"),
        (dict(path=oxe["unknown"]), "match no known layout"),
        (dict(path=oxe["bridge"], layout="oxe_kuka"), "layout=oxe_kuka: the dataset lacks"),
        (dict(path=str(BRIDGE_SLICE), camera="image_9"), r"camera=image_9: the dataset has no such camera; it has \['image_0'"),
        (dict(path=str(BRIDGE_SLICE), splits=["test"]), r"'test' is not a split .* it has \['train', 'val'\]"),
    ]
    for cfg, pattern in cases:
        with pytest.raises(SourceError, match=pattern):
            open_source("d", rlds(**cfg))


def test_max_episodes_beyond_the_split_is_a_warning(tmp_path, oxe, caplog):
    # the logger's level set here: what earlier tests in this process configured does not matter
    with caplog.at_level(logging.WARNING, logger="dmlram.sources.rlds"):
        source = open_source("d", rlds(path=oxe["kuka"], max_episodes=50))
    assert source.total == 8 and "max_episodes=50 is more than split train holds (8)" in caplog.text


def test_truncated_shard_stops_with_no_output(tmp_path):
    copy = tmp_path / "bridge"
    shutil.copytree(BRIDGE_SLICE, copy)
    shard = copy / "bridge_dataset-train.tfrecord-00000-of-00001"
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    source = open_source("d", rlds(path=str(copy), max_episodes=25))
    with pytest.raises(SourceError, match="shard bridge_dataset-train.tfrecord-00000-of-00001 .split train. .* truncated or corrupt"):
        write_episodes(tmp_path / "raw", source.meta, source.episodes())
    assert not (tmp_path / "raw").exists() or list((tmp_path / "raw").iterdir()) == []
