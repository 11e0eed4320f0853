"""Batched fits (dmlram.models.ensemble): many image heads fitted as one model, each member
exactly what it is alone: the same curve as the one-network path (no dropout: the same draws),
the same curve alone as beside other members (with dropout: each member's own generator), its own
early stopping, and the same bytes on every run."""

import numpy as np
import pytest
import torch

from dmlram.data.features import FrameStore
from dmlram.data.windows import WindowStore, read_window_index
from dmlram.features.featurize import EmbedJob, featurize
from dmlram.models.crossfit import assemble, crossfit, crossfit_plan
from dmlram.models.image import ImageModel, fit_heads_batched

from conftest import section


@pytest.fixture(scope="module")
def image_model(tiny_in_parts, tmp_path_factory):
    raw, windows = tiny_in_parts
    features = tmp_path_factory.mktemp("ensemble-features") / "features"
    featurize(raw, features, EmbedJob("resnet", "random", 32, "fp32", "cpu", 0, batch_size=16), engine="local")

    def make(**head):
        store = WindowStore(windows, ["frame_rows", "target"], cache_parts=8)
        hp = section("image.head", **{"hidden": 16, "epochs": 12, "patience": 3, "batch_size": 16, **head})
        return ImageModel(FrameStore(features, store, cache_parts=8), store, hp, buffer_parts=8), read_window_index(windows)

    return make


def curves(fitted):
    return np.array([[h["train_loss"], h["val_loss"]] for h in fitted.history])


def test_a_member_follows_the_one_network_fit_without_dropout(image_model):
    torch.set_num_threads(1)
    model, index = image_model(dropout=0.0)
    plan = crossfit_plan(index, seed=5)
    batched = fit_heads_batched([(model, f) for f in plan], model.hp)
    alone = crossfit(index, model.fit, model.predict, seed=5)
    for f, (fitted, _) in zip(plan[:-1], batched[:-1]):
        reference = alone.per_fold[f.fold]
        assert len(fitted.history) == len(reference.history) and fitted.best_epoch == reference.best_epoch
        np.testing.assert_allclose(curves(fitted), curves(reference), rtol=2e-4, atol=1e-6)
    together = assemble(index, plan, [p for _, p in batched], [f for f, _ in batched], label="t")
    np.testing.assert_allclose(together.preds, alone.preds, rtol=1e-3, atol=1e-4)
    np.testing.assert_array_equal(together.produced_by, alone.produced_by)


def test_with_dropout_a_member_beside_others_is_the_member_alone_and_stops_on_its_own(image_model):
    torch.set_num_threads(1)
    model, index = image_model(dropout=0.1, patience=2, epochs=30)
    plan = crossfit_plan(index, seed=2)
    together = fit_heads_batched([(model, f) for f in plan], model.hp)
    for i in (0, len(plan) - 1):
        (alone, alone_pred), = fit_heads_batched([(model, plan[i])], model.hp)
        np.testing.assert_allclose(curves(together[i][0]), curves(alone), rtol=2e-4, atol=1e-6)
        np.testing.assert_allclose(together[i][1], alone_pred, rtol=1e-3, atol=1e-4)
    stops = [len(f.history) for f, _ in together]
    assert len(set(stops)) > 1  # each stopped on its own val curve ...
    for fitted, _ in together:  # ... after `patience` epochs without a better val loss, its best epoch kept
        vals = [h["val_loss"] for h in fitted.history]
        assert fitted.best_epoch == int(np.argmin(vals)) and fitted.best_val == pytest.approx(min(vals))
        assert len(vals) == model.hp.epochs or len(vals) - 1 - fitted.best_epoch == model.hp.patience


def test_two_runs_give_the_same_bytes(image_model):
    torch.set_num_threads(1)
    model, index = image_model()
    plan = crossfit_plan(index, seed=1)
    runs = [fit_heads_batched([(model, f) for f in plan], model.hp) for _ in range(2)]
    for (a, pa), (b, pb) in zip(*runs):
        assert pa.tobytes() == pb.tobytes() and curves(a).tobytes() == curves(b).tobytes()
        assert all(torch.equal(x, y) for x, y in zip(a.model.state_dict().values(), b.model.state_dict().values()))


def test_a_late_fusion_member_follows_the_one_network_fit(tiny_in_parts):
    """The late CNN batched by grouped convolutions: every fold's curve and prediction are the
    one-network fit's (no dropout in it: the same draws)."""
    from dmlram.models.fusion import FusionModel, fit_fusions_batched

    torch.set_num_threads(1)
    index = read_window_index(tiny_in_parts[1])
    rng = np.random.default_rng(0)
    target = rng.normal(size=(len(index), 7)).astype(np.float32)
    hp = section("fusion", epochs=10, patience=3, batch_size=16)
    models = [FusionModel(target + rng.normal(scale=s, size=target.shape), target + rng.normal(scale=1.0, size=target.shape),
                          target, hp) for s in (0.5, 2.0)]
    plans = [crossfit_plan(index, seed=s) for s in (0, 7)]
    batched = fit_fusions_batched([(m, f) for m, plan in zip(models, plans) for f in plan], hp)
    at = 0
    for model, plan, seed in zip(models, plans, (0, 7)):
        alone = crossfit(index, model.fit, model.predict, seed=seed)
        mine = batched[at:at + len(plan)]
        at += len(plan)
        for f, (fitted, _) in zip(plan[:-1], mine[:-1]):
            np.testing.assert_allclose(curves(fitted), curves(alone.per_fold[f.fold]), rtol=2e-4, atol=1e-6)
        together = assemble(index, plan, [p for _, p in mine], [f for f, _ in mine], label="t")
        np.testing.assert_allclose(together.preds, alone.preds, rtol=1e-3, atol=1e-4)
