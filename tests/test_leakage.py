"""Properties that would break if information leaked from held-out episodes, or if training
were not reproducible."""

import dataclasses

import numpy as np
import pytest

from dmlram.data.contract import read_steps
from dmlram.data.features import FrameStore
from dmlram.evaluation.metrics import bootstrap_draws, paired_difference
from dmlram.features.featurize import EmbedJob, featurize
from dmlram.models.crossfit import crossfit
from dmlram.models.fusion import FusionModel
from dmlram.models.image import ImageModel
from dmlram.models.state import StateModel

from conftest import section
from memory import build_windows

HEAD = section("image.head", hidden=16, epochs=30, patience=5)


@pytest.fixture(scope="module")
def data(tiny_steps, tmp_path_factory):
    steps, meta = read_steps(tiny_steps[0])
    windows = build_windows(steps, meta, section("window", folds=3), seed=0)
    out = tmp_path_factory.mktemp("f") / "resnet"
    featurize(tiny_steps[0], out, EmbedJob("resnet", "random", 32, "fp32", "cpu", 0, batch_size=32), engine="local")
    return windows, FrameStore(out, windows, cache_parts=4)


def test_training_is_deterministic_and_seeded(data):
    windows, emb = data
    runs = [crossfit(windows, m.fit, m.predict, seed=seed).preds for seed in (0, 0, 1)
            for m in [ImageModel(emb, windows, HEAD, buffer_parts=2)]]
    assert np.array_equal(runs[0], runs[1])
    assert not np.allclose(runs[0], runs[2])


def test_with_targets_shuffled_across_episodes_nothing_beats_the_mean(data):
    windows, emb = data
    rng = np.random.default_rng(0)
    # a copy with any link from target to episode gone (the module's windows stay as they are)
    windows = dataclasses.replace(windows, target=windows.target[rng.permutation(len(windows))])
    test = windows.split == "test"
    draws = bootstrap_draws(len(np.unique(windows.episode[test])), 500, seed=0)
    image = ImageModel(emb, windows, HEAD, buffer_parts=2)
    state = StateModel("rf", windows, section("state"))
    image_pred = crossfit(windows, image.fit, image.predict, seed=0).preds
    state_pred = crossfit(windows, state.fit, state.predict, seed=0).preds
    fusion = FusionModel(image_pred, state_pred, windows.target, section("fusion", epochs=30, patience=5))
    fused = crossfit(windows, fusion.fit, fusion.predict, seed=0).preds
    mean = np.zeros_like(windows.target)  # the train-mean baseline on the standardised scale
    for name, pred in (("image", image_pred), ("state", state_pred), ("fusion", fused)):
        diff = paired_difference(pred[test], mean[test], windows.target[test], windows.episode[test], draws, 0.95)
        assert not diff["a_better"], f"{name} beats the mean on shuffled targets: {diff}"
