"""The models that train on features read them part by part (features.FrameStore and
parts.part_buffered_order): the same embeddings as reading them whole, a bounded number of
parts at a time, and the cache size never changes the numbers."""

import dataclasses

import numpy as np
import pytest

from dmlram.core.errors import ContractError
from dmlram.data.features import FrameStore, read_features
from dmlram.data.parts import part_buffered_order
from dmlram.data.windows import WindowStore, read_window_index, read_windows
from dmlram.features.featurize import EmbedJob, featurize
from dmlram.models.crossfit import crossfit
from dmlram.models.image import ImageModel

from conftest import section
from memory import in_memory

HEAD = section("image.head", hidden=16, epochs=4, patience=2, batch_size=16)


@pytest.fixture(scope="module")
def parted(tiny_in_parts, tmp_path_factory):
    """The tiny dataset in 4 parts: its windows (in memory), their folder and resnet features."""
    raw, windows = tiny_in_parts
    features = tmp_path_factory.mktemp("parted-features") / "features"
    featurize(raw, features, EmbedJob("resnet", "random", 32, "fp32", "cpu", 0, batch_size=16), engine="local")
    return in_memory(read_windows(windows)), features, windows


def test_take_gives_the_stored_rows_holding_at_most_the_cache(parted):
    windows, folder, _ = parted
    whole = read_features(folder)[0]
    store = FrameStore(folder, windows, cache_parts=1)
    assert len(store.parts.offsets) - 1 == 4 and len(store) == len(whole)
    rows = np.random.default_rng(0).permutation(len(whole))[:50]
    assert np.array_equal(store.take(rows), whole[rows])
    assert store.parts.held == 1 and store.reads >= 4  # it had to read every part, and kept one


def test_part_buffered_order_is_a_permutation_that_visits_a_few_parts_at_a_time():
    idx = np.arange(100)
    part = np.repeat(np.arange(10), 10)
    order = part_buffered_order(np.random.default_rng(0), idx, part, buffer_parts=3)
    assert sorted(order.tolist()) == idx.tolist()
    groups = [set(part[order[s:s + 30]].tolist()) for s in (0, 30, 60)]
    assert all(len(g) == 3 for g in groups) and len(set.union(*groups)) == 9  # 3 parts per group, none twice
    # with at most buffer_parts parts: one global permutation (what the default run does)
    rng_a, rng_b = np.random.default_rng(1), np.random.default_rng(1)
    assert np.array_equal(part_buffered_order(rng_a, idx, part, buffer_parts=10), rng_b.permutation(idx))


def test_the_image_head_trains_a_part_at_a_time_and_the_caches_do_not_change_it(parted):
    whole, folder, windows_dir = parted
    windows = WindowStore(windows_dir, ["frame_rows", "target"], cache_parts=2)
    small = FrameStore(folder, windows, cache_parts=2)
    seen = []  # the parts each batch's frames came from
    take = small.take
    small.take = lambda rows: (seen.append(set(small.part_of(rows).tolist())), take(rows))[1]
    model = ImageModel(small, windows, HEAD, buffer_parts=1)
    streamed = crossfit(read_window_index(windows_dir), model.fit, model.predict, seed=0).preds
    assert np.isfinite(streamed).all()
    # the first fit's first reads: its standardiser's reduce (a part per call), then its first
    # epoch's batches (one part per group, a batch may straddle two)
    first = seen[:8]
    assert max(len(s) for s in first) <= 2 and len(set.union(*first)) > 1
    assert windows.parts.held <= 2 and small.parts.held <= 2
    # the windows held in memory and a cache big enough for every part give the same
    # predictions: the stores only bound what is held
    big = FrameStore(folder, whole, cache_parts=8)
    again = crossfit(whole, *(lambda m: (m.fit, m.predict))(ImageModel(big, whole, HEAD, buffer_parts=1)), seed=0).preds
    assert np.array_equal(streamed, again) and big.reads == 4


def test_features_of_other_windows_are_refused(parted):
    windows, folder, _ = parted
    with pytest.raises(ContractError, match="come from different fetches"):
        FrameStore(folder, dataclasses.replace(windows, step=windows.step + 1), cache_parts=1)
