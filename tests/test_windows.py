import numpy as np
import pandas as pd
import pytest

from dmlram.core.errors import ContractError
from dmlram.data.contract import read_steps, vectors
from dmlram.data.windows import Moments, assign_splits, history_index, read_windows, window_dataset

from conftest import section
from memory import build_windows, write_windows


def test_history_padding_repeats_the_first_frame():
    episode = np.array([0, 0, 0, 0, 1, 1])
    idx = history_index(episode, 3)
    assert idx.tolist() == [[0, 0, 0], [0, 0, 1], [0, 1, 2], [1, 2, 3], [4, 4, 4], [4, 4, 5]]


def test_splits_are_by_episode_with_folds_on_train_only():
    eps = pd.DataFrame({"episode": np.arange(30), "source_split": "train"})
    out = assign_splits(eps, section("window", folds=4), seed=1, dataset="d")
    assert out["split"].value_counts().to_dict() == {"train": 20, "test": 6, "val": 4}
    assert set(out.loc[out["split"] != "train", "fold"]) == {-1}
    train = out[out["split"] == "train"]
    assert sorted(train["fold"].value_counts().tolist()) == [5, 5, 5, 5]
    other = assign_splits(eps, section("window", folds=4), seed=2, dataset="d")
    assert not (other["split"] == out["split"]).all()  # the seed matters


def test_a_source_test_split_stays_test():
    eps = pd.DataFrame({"episode": np.arange(12), "source_split": ["train"] * 9 + ["test"] * 3})
    out = assign_splits(eps, section("window", folds=3), seed=0, dataset="d")
    assert out.loc[out["source_split"] == "test", "split"].eq("test").all()
    assert (out.loc[out["source_split"] == "train", "split"] != "test").all()


def test_too_few_episodes_says_how_many_it_has_and_needs():
    eps = pd.DataFrame({"episode": np.arange(5), "source_split": "train"})
    with pytest.raises(ContractError, match=r"5 episode\(s\).*needs at least 7.*window.folds=5"):
        assign_splits(eps, section("window", folds=5), seed=0, dataset="d")


def test_windows_no_leak_and_train_only_statistics(tiny_steps, tmp_path):
    path, _ = tiny_steps
    steps, meta = read_steps(path)
    w = build_windows(steps, meta, section("window", folds=3), seed=0)
    by_episode = pd.DataFrame({"e": w.episode, "s": w.split, "f": w.fold}).groupby("e").nunique()
    assert (by_episode["s"] == 1).all() and (by_episode["f"] == 1).all()  # one split and fold per episode
    action = vectors(steps, "action")
    train = w.split == "train"
    assert np.allclose(w.norm["action_mean"], action[train].mean(0), atol=1e-5)
    assert np.allclose(w.target[train].mean(0), 0, atol=1e-4)
    # statistics ignore val/test: corrupting their actions changes nothing in norm.json
    poisoned = steps.set_column(steps.schema.get_field_index("action"), "action",
                                _replace(steps["action"], np.where(train[:, None], action, 1e3)))
    w2 = build_windows(poisoned, meta, section("window", folds=3), seed=0)
    assert w2.norm["action_mean"] == w.norm["action_mean"] and w2.norm["action_std"] == w.norm["action_std"]
    # frames referenced, with the previous action zero at each episode start
    assert w.frame_rows.shape == (len(steps), 3) and (w.frame_rows[:, 2] == np.arange(len(steps))).all()
    starts = w.step == 0
    assert np.allclose(w.to_raw(w.prev_action[starts]), 0, atol=1e-5)
    write_windows(tmp_path / "w", w)
    back = read_windows(tmp_path / "w")
    assert (back.split == w.split).all() and np.array_equal(back.state, w.state)


def test_state_history_longer_than_every_episode(tiny_steps):
    steps, meta = read_steps(tiny_steps[0])
    with pytest.raises(ContractError, match="window.state_history=99 is longer than every episode"):
        build_windows(steps, meta, section("window", folds=3, state_history=99), seed=0)


def _replace(column, values):
    import pyarrow as pa

    return pa.FixedSizeListArray.from_arrays(pa.array(values.astype(np.float32).reshape(-1)), values.shape[1])


def test_moments_merged_over_parts_equal_the_whole():
    x = np.random.default_rng(0).normal(5.0, [0.01, 1.0, 100.0], size=(1000, 3)).astype(np.float32)
    m = Moments()
    for chunk in np.array_split(x, [1, 7, 500, 999]):
        m.add(chunk)
    whole = x.astype(np.float64)
    assert m.n == 1000
    assert np.allclose(m.mean, whole.mean(0), rtol=1e-12) and np.allclose(m.std(), whole.std(0), rtol=1e-9)
    assert m.scale()[1][0] == np.float32(whole.std(0)[0])  # a small std is kept, not floored


def test_the_stage_streams_parts_and_gives_the_in_memory_windows(tiny_steps, tmp_path):
    """window_dataset over 3-episode parts writes one windows part per raw part, and its windows
    equal build_windows over the whole table (frame rows global, statistics reduced over parts)."""
    from dmlram.core.params import validate_params
    from dmlram.data.contract import read_meta
    from dmlram.sources.source import open_source

    from conftest import tiny_params
    from memory import write_episodes

    source = open_source("tiny", validate_params(tiny_params()).dataset("tiny"))
    write_episodes(tmp_path / "raw", source.meta, source.episodes(), episodes_per_part=3)
    meta = read_meta(tmp_path / "raw")
    assert len(meta["parts"]) > 2
    cfg = section("window", folds=3)
    norm = window_dataset(tmp_path / "raw", tmp_path / "w", cfg, seed=0)
    assert sorted(p.name for p in (tmp_path / "w").glob("part-*.parquet")) == [p["file"] for p in meta["parts"]]
    streamed = read_windows(tmp_path / "w")
    steps, _ = read_steps(tmp_path / "raw")
    whole = build_windows(steps, meta, cfg, seed=0)
    assert np.array_equal(streamed.frame_rows, whole.frame_rows) and (streamed.split == whole.split).all()
    assert np.array_equal(streamed.fold, whole.fold) and np.array_equal(streamed.action, whole.action)
    assert np.allclose(streamed.state, whole.state, atol=1e-5) and np.allclose(streamed.target, whole.target, atol=1e-5)
    assert norm["rows_per_split"] == whole.norm["rows_per_split"] and norm["train_rows"] == int((whole.split == "train").sum())
    # every window's last frame is its own step, in the parts' global row order
    episode = steps["episode"].to_numpy()
    assert (episode[streamed.frame_rows[:, -1]] == streamed.episode).all()
