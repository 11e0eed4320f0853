"""The early, hybrid and language fusion strategies: trained with the late fusion's protocol,
seeded, saved and loaded beside their class; the language ones learn what only the instruction tells."""

import numpy as np
import pytest
import torch

from dmlram.core.params import FUSION_STRATEGIES
from dmlram.data.contract import read_steps
from dmlram.data.features import FrameStore
from dmlram.data.language import WindowInstructions
from dmlram.features.featurize import EmbedJob, featurize
from dmlram.models.crossfit import crossfit
from dmlram.models.fusion import (
    STRATEGIES,
    EarlyFusionModel,
    EarlyFusionNet,
    EarlyLanguageNet,
    FusionModel,
    HybridFusionModel,
    HybridFusionNet,
    LateLanguageModel,
    LateLanguageNet,
)
from dmlram.models.image import ImageModel
from dmlram.models.state import StateModel

from conftest import section
from memory import build_windows

FUSION = section("fusion", epochs=8, patience=3, hidden=16, projection=4)


@pytest.fixture(scope="module")
def data(tiny_steps, tmp_path_factory):
    steps, meta = read_steps(tiny_steps[0])
    windows = build_windows(steps, meta, section("window", folds=3), seed=0)
    out = tmp_path_factory.mktemp("f") / "resnet"
    featurize(tiny_steps[0], out, EmbedJob("resnet", "random", 32, "fp32", "cpu", 0, batch_size=32), engine="local")
    emb = FrameStore(out, windows, cache_parts=4)
    image = ImageModel(emb, windows, section("image.head", hidden=16, epochs=5, patience=2), 2)
    state = StateModel("rf", windows, section("state"))
    image_pred = crossfit(windows, image.fit, image.predict, seed=0).preds
    state_pred = crossfit(windows, state.fit, state.predict, seed=0).preds
    return windows, emb, image_pred, state_pred


def test_early_fusion_is_seeded_and_predicts_every_row(data):
    windows, emb, _, _ = data
    model = EarlyFusionModel(emb, windows, FUSION, 2)
    a, b, c = (crossfit(windows, model.fit, model.predict, seed=s) for s in (0, 0, 1))
    assert a.preds.shape == windows.target.shape and np.isfinite(a.preds).all()
    assert np.array_equal(a.preds, b.preds) and not np.allclose(a.preds, c.preds)
    train = windows.split == "train"
    assert (a.produced_by[train] == windows.fold[train]).all()  # out of fold on train


def test_hybrid_sees_the_predictions_and_the_projections(data):
    windows, emb, image_pred, state_pred = data
    model = HybridFusionModel(image_pred, state_pred, emb, windows, FUSION, 2)
    result = crossfit(windows, model.fit, model.predict, seed=0)
    net = result.final.model
    assert isinstance(net, HybridFusionNet) and net.image_projection.out_features == 4
    rows = np.flatnonzero(windows.split == "test")[:5]
    base = model.predict(result.final, rows)
    model.preds = model.preds.copy()
    model.preds[rows] += 1.0  # the inputs' predictions matter
    assert not np.allclose(model.predict(result.final, rows), base)


def test_every_strategy_is_one_registered_class_built_by_name(data):
    """The fuse_strategies stage builds a strategy from its params name alone: what the class
    declares it needs, nothing else; a missing input says which."""
    windows, emb, image_pred, state_pred = data
    assert tuple(STRATEGIES) == FUSION_STRATEGIES
    available = {"image_pred": image_pred, "state_pred": state_pred, "target": windows.target, "frames": emb,
                 "windows": windows, "instruction": instructions_of(windows)[0]}
    built = {name: cls.build(available, FUSION, 2) for name, cls in STRATEGIES.items()}
    assert isinstance(built["early"], EarlyFusionModel) and isinstance(built["hybrid"], HybridFusionModel)
    rows = np.flatnonzero(windows.split == "train")
    late = crossfit(windows, built["late"].fit, built["late"].predict, seed=0)
    assert late.preds.shape == windows.target.shape and len(rows)
    assert STRATEGIES["late"].inputs("vgg16", "rf") == ["image-vgg16", "state-rf"]
    assert "state-rf" not in STRATEGIES["early"].inputs("vgg16", "rf") and not STRATEGIES["early"].uses_regressor
    with pytest.raises(ValueError, match=r"'hybrid' needs \['frames', 'windows'\]"):
        STRATEGIES["hybrid"].build({"image_pred": image_pred, "state_pred": state_pred}, FUSION, 2)


def instructions_of(windows, dim: int = 6):
    """Two instructions, by step parity (so that train, val and test each hold both: the tiny
    set has one val episode), as random unit embeddings (an encoder's stand-in)."""
    rng = np.random.default_rng(0)
    table = rng.normal(size=(2, dim)).astype(np.float32)
    ids = (windows.step % 2).astype(np.int64)
    return WindowInstructions(ids, table / np.linalg.norm(table, axis=1, keepdims=True)), ids


def test_the_late_fusion_with_language_learns_what_only_the_instruction_tells(data):
    """A target whose first dimension the instruction alone decides (+3 or -3; the image and
    state models' predictions are of the recorded target): late fusion cannot know it, the
    late fusion with the instruction as a third input does."""
    windows, _, image_pred, state_pred = data
    instruction, ids = instructions_of(windows)
    target = windows.target.copy()
    target[:, 0] = np.where(ids == 1, -3.0, 3.0)
    hp = section("fusion", epochs=150, patience=20, projection=4, channels=4, lr=0.01, batch_size=8)
    train, val, test = (np.flatnonzero(windows.split == s) for s in ("train", "val", "test"))

    def test_mse(model) -> float:  # one fit on train (early stopping on val), scored on test
        preds = model.predict(model.fit(train, val, seed=0), test)
        return float(((preds[:, 0] - target[test, 0]) ** 2).mean())

    with_language = test_mse(LateLanguageModel(image_pred, state_pred, target, instruction, hp))
    without = test_mse(FusionModel(image_pred, state_pred, target, hp))
    assert with_language < 0.5 * without, (with_language, without)


@pytest.mark.parametrize("cls", [EarlyFusionNet, HybridFusionNet, LateLanguageNet, EarlyLanguageNet])
def test_saved_beside_its_class_and_loaded_back(cls, tmp_path):
    kwargs = {"dim": 8, "state_dim": 5, "action_dim": 7}
    kwargs |= {"hidden": 4, "dropout": 0.0} if cls is EarlyFusionNet else {"channels": 3, "kernel_size": 3, "projection": 2}
    if cls is LateLanguageNet:
        kwargs = {"action_dim": 7, "channels": 3, "kernel_size": 3, "text_dim": 6, "projection": 2}
    elif cls is EarlyLanguageNet:
        kwargs |= {"hidden": 4, "dropout": 0.0, "text_dim": 6}
        kwargs = {k: v for k, v in kwargs.items() if k not in ("channels", "kernel_size", "projection")}
    torch.manual_seed(0)
    net = cls(**kwargs).eval()
    net.save(tmp_path / "m.safetensors", {"note": "x"})
    back, info = cls.load(tmp_path / "m.safetensors")
    assert info == {"note": "x"} and back.config == net.config
    for (k, v), (k2, v2) in zip(net.state_dict().items(), back.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)


def test_saving_the_same_models_twice_gives_the_same_bytes(tmp_path):
    """DVC compares hashes: a model saved again unchanged must be the same file (safetensors
    writes its metadata in hash order, skops stamps its zip with the time)."""
    import time

    import numpy as np
    from sklearn.ensemble import RandomForestRegressor

    from dmlram.models.state import load_estimator, save_estimator

    torch.manual_seed(0)
    net = HybridFusionNet(dim=8, state_dim=5, action_dim=7, channels=3, kernel_size=3, projection=2).eval()
    forest = RandomForestRegressor(n_estimators=3, random_state=0).fit(np.random.rand(20, 4), np.random.rand(20, 2))
    for k in range(4):
        net.save(tmp_path / f"net{k}.safetensors", {"note": "x", "epochs": [1, 2]})
    save_estimator(forest, tmp_path / "a.skops")
    time.sleep(2.1)  # zip timestamps have a 2 s resolution
    save_estimator(forest, tmp_path / "b.skops")
    assert len({(tmp_path / f"net{k}.safetensors").read_bytes() for k in range(4)}) == 1
    assert (tmp_path / "a.skops").read_bytes() == (tmp_path / "b.skops").read_bytes()
    x = np.random.rand(5, 4)
    assert np.array_equal(load_estimator(tmp_path / "a.skops").predict(x), forest.predict(x))
