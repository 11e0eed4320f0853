"""Explanations of the headline pair (dmlram.analysis.explain): modality occlusion, state-group permutation
importance and image saliency, on tiny synthetic models; and the explain stage on a tiny pipeline."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from dmlram.analysis.explain.figures import plot_modalities, plot_saliency, plot_state_importance
from dmlram.analysis.explain.importance import group_columns, group_permutation_importance, state_groups
from dmlram.analysis.explain.occlusion import OCCLUSIONS, modality_occlusion, occluded_predictions, occlusion_means
from dmlram.analysis.explain.saliency import baseline_for, choose_frames, preprocess_float, saliency_maps
from dmlram.data.windows import state_features
from dmlram.models.fusion import FusionCNN, FusionModel

from conftest import section

SIM_NAMES = [f"j{i}_{k}" for k in ("pos", "vel", "effort") for i in range(2)] + \
    ["ee_x", "ee_y", "ee_z", "gripper_opening"]


# --- modalities ------------------------------------------------------------------------------------

def fusion_data(n=300, a=3, seed=0):
    """The target is the image channel; the state channel is noise."""
    rng = np.random.default_rng(seed)
    image = rng.normal(size=(n, a)).astype(np.float32)
    state = rng.normal(size=(n, a)).astype(np.float32)
    target = (image + 0.05 * rng.normal(size=(n, a))).astype(np.float32)
    train = np.zeros(n, bool)
    train[: int(0.7 * n)] = True
    return image, state, target, train, ~train


def test_occluding_both_inputs_gives_the_prediction_for_the_mean_inputs():
    image, state, target, train, test = fusion_data()
    torch.manual_seed(0)
    fusion = FusionCNN(action_dim=3, channels=4, kernel_size=3).eval()
    means = occlusion_means(image, state, train)
    np.testing.assert_allclose(means["image"], image[train].mean(0), rtol=1e-6)
    preds = occluded_predictions(fusion, image[test], state[test], means)
    with torch.no_grad():
        at_mean = fusion(torch.from_numpy(np.stack([means["image"], means["state"]])[None])).numpy()[0]
    np.testing.assert_allclose(preds["both_occluded"], np.broadcast_to(at_mean, preds["both_occluded"].shape), atol=1e-6)
    result = modality_occlusion(fusion, means, image[test], state[test], target[test], ["a", "b", "c"])
    expected = ((at_mean - target[test]) ** 2).mean(0)
    got = [result["mse"]["both_occluded"]["per_dimension"][k] for k in "abc"]
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    assert set(result["mse"]) == set(OCCLUSIONS)


def test_occluding_the_modality_the_fusion_relies_on_raises_its_mse():
    image, state, target, train, test = fusion_data()
    hp = section("fusion", epochs=60, patience=60, channels=8, lr=0.01)
    model = FusionModel(image, state, target, hp)
    fitted = model.fit(np.flatnonzero(train), np.flatnonzero(test), seed=0)
    means = occlusion_means(image, state, train)
    result = modality_occlusion(fitted.model, means, image[test], state[test], target[test], ["a", "b", "c"])
    mse = {k: v["mean"] for k, v in result["mse"].items()}
    assert mse["intact"] < 0.2
    assert mse["image_occluded"] > 0.8 > mse["state_occluded"]  # the target is the image channel
    assert mse["image_occluded"] > mse["intact"] and mse["state_occluded"] != mse["intact"]
    assert result["mse_increase"]["image_occluded"] > 5 * abs(result["mse_increase"]["state_occluded"])


# --- state groups ----------------------------------------------------------------------------------

def test_state_groups_from_names_and_a_fallback_for_unknown_ones():
    groups = state_groups(SIM_NAMES)
    assert groups == {"joint positions": [0, 1], "joint velocities": [2, 3], "joint efforts": [4, 5],
                      "end-effector pose": [6, 7, 8], "gripper": [9]}
    assert state_groups(["tool_x", "tool_qw", "gripper_closed"]) == {"end-effector pose": [0, 1], "gripper": [2]}
    assert state_groups(["s0", "s1", "ee_x"]) == {"s0": [0], "s1": [1], "end-effector pose": [2]}


@pytest.mark.parametrize("history", [1, 3])
def test_group_columns_are_exactly_the_feature_columns_a_group_moves(history):
    s = len(SIM_NAMES)
    rng = np.random.default_rng(0)
    for idx in state_groups(SIM_NAMES).values():
        window = np.zeros((5, history, s), np.float32)
        window[:, :, idx] = rng.normal(size=(5, history, len(idx)))
        feats = state_features(window.reshape(5, -1), history)
        moved = np.flatnonzero(np.abs(feats).sum(0) > 0)
        cols = group_columns(idx, s, history)
        assert set(moved) <= set(cols) and len(cols) == len(idx) * (2 * history - 1)
    all_cols = np.concatenate([group_columns(i, s, history) for i in state_groups(SIM_NAMES).values()])
    assert sorted(all_cols) == list(range(s * (2 * history - 1)))  # a partition of the features


def synthetic_state(n=240, history=3, seed=0):
    """Features of a state window whose target depends on the positions only (a linear model fits it)."""
    from sklearn.linear_model import LinearRegression

    s = len(SIM_NAMES)
    rng = np.random.default_rng(seed)
    window = rng.normal(size=(n, history * s)).astype(np.float32)
    x = state_features(window, history)
    pos = group_columns([0, 1], s, history)
    y = np.stack([x[:, pos[:3]].sum(1), x[:, pos[-1]]], 1) + 0.01 * rng.normal(size=(n, 2))
    model = LinearRegression().fit(x[: n // 2], y[: n // 2])
    groups = {g: group_columns(i, s, history) for g, i in state_groups(SIM_NAMES).items()}
    return model, x[n // 2:], y[n // 2:], groups


def test_permuting_a_relevant_group_costs_mse_and_an_irrelevant_one_does_not():
    model, x, y, groups = synthetic_state()
    result = group_permutation_importance(model.predict, x, y, groups, n_repeats=5, seed=0)["model"]
    imp = {g: v["mse_increase_mean"] for g, v in result["groups"].items()}
    assert imp["joint positions"] > 1.0
    for g in ("joint velocities", "joint efforts", "end-effector pose", "gripper"):
        assert abs(imp[g]) < 1e-3 * imp["joint positions"], (g, imp)
    assert result["baseline_mse"] < 1e-3
    assert all(len(v["mse_increases"]) == 5 for v in result["groups"].values())


def test_one_column_groups_reproduce_sklearn_permutation_importance():
    from sklearn.inspection import permutation_importance

    model, x, y, _ = synthetic_state()
    cols = {str(c): [c] for c in range(x.shape[1])}
    ours = group_permutation_importance(model.predict, x, y, cols, n_repeats=4, seed=3)["model"]["groups"]
    ref = permutation_importance(model, x, y, scoring="neg_mean_squared_error", n_repeats=4, random_state=3)
    np.testing.assert_allclose([ours[str(c)]["mse_increase_mean"] for c in range(x.shape[1])], ref.importances_mean,
                               rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose([ours[str(c)]["mse_increase_std"] for c in range(x.shape[1])], ref.importances_std,
                               rtol=1e-5, atol=1e-8)


def test_importance_is_deterministic_for_a_seed_and_several_outputs_share_the_permutations():
    model, x, y, groups = synthetic_state()
    both = lambda f: {"a": model.predict(f), "b": model.predict(f)}
    first = group_permutation_importance(both, x, y, groups, n_repeats=3, seed=1)
    again = group_permutation_importance(both, x, y, groups, n_repeats=3, seed=1)
    other = group_permutation_importance(both, x, y, groups, n_repeats=3, seed=2)
    assert first == again and first["a"] == first["b"]
    assert first["a"]["groups"]["joint positions"] != other["a"]["groups"]["joint positions"]


# --- saliency --------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def image_model():
    from dmlram.features.embedder import Embedder
    from dmlram.models.image import ImageHead

    embedder = Embedder("resnet", "random", 32, "fp32", "cpu", 0)
    torch.manual_seed(0)
    head = ImageHead(dim=2048, action_dim=3, hidden=8, dropout=0.0).eval()
    return embedder, head


def frames_batch(k=2, h=36, w=44, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (k, 3, h, w, 3), dtype=np.uint8)


def test_the_float_preprocessing_matches_the_embedders_uint8_path(image_model):
    embedder, _ = image_model
    x = torch.from_numpy(frames_batch()[0]).permute(0, 3, 1, 2)
    ref = embedder.preprocess(x)
    got = preprocess_float(embedder.preprocess, x.float())
    assert got.shape == ref.shape and float((got - ref).abs().max()) < 0.03  # the uint8 path's rounding only


def test_saliency_maps_are_finite_frame_sized_and_deterministic(image_model):
    embedder, head = image_model
    frames = frames_batch()
    maps, info = saliency_maps(embedder, head, frames, n_steps=4)
    assert maps.shape == (2, 36, 44) and maps.dtype == np.float32 and np.isfinite(maps).all()
    assert np.abs(maps).sum() > 0
    for f in info:
        assert np.isfinite([f["scalar_at_frame"], f["convergence_delta"]]).all()
        assert f["max_abs_diff_vs_embedder_path"] < 0.05
    again, _ = saliency_maps(embedder, head, frames, n_steps=4)
    np.testing.assert_array_equal(maps, again)
    one_dim, _ = saliency_maps(embedder, head, frames[:1], target=1, baseline="black", n_steps=4)
    assert one_dim.shape == (1, 36, 44) and np.isfinite(one_dim).all()


def test_baselines_keep_the_frame_shape():
    x = torch.rand(1, 3, 36, 44) * 255
    blur = baseline_for(x, "blur")
    assert blur.shape == x.shape and float(blur.std()) < float(x.std())
    assert float(baseline_for(x, "black").abs().max()) == 0
    with pytest.raises(ValueError):
        baseline_for(x, "noise")


def test_frames_are_chosen_from_distinct_test_episodes_with_a_history():
    episode = np.repeat(np.arange(6), 5)
    step = np.tile(np.arange(5), 6)
    split = np.where(episode >= 3, "test", "train")
    windows = SimpleNamespace(episode=episode, step=step, mask=lambda s: split == s)
    rows = choose_frames(windows, 4, seed=0)
    assert len(rows) == 4 and (split[rows] == "test").all()
    assert len(set(episode[rows])) == 3 and (step[rows] >= 2).all()
    np.testing.assert_array_equal(rows, choose_frames(windows, 4, seed=0))
    # the stage reads the test rows only: the same rows, counted among them
    test = np.flatnonzero(split == "test")
    only = SimpleNamespace(episode=episode[test], step=step[test], mask=lambda s: np.full(len(test), s == "test"))
    for n in (4, 12):  # fewer frames than test episodes, and more (then more steps of the same episodes)
        np.testing.assert_array_equal(test[choose_frames(only, n, seed=1)], choose_frames(windows, n, seed=1))


def test_the_plots_are_written(tmp_path, image_model):
    image, state, target, train, test = fusion_data()
    torch.manual_seed(0)
    fusion = FusionCNN(action_dim=3, channels=4, kernel_size=3).eval()
    means = occlusion_means(image, state, train)
    plot_modalities(modality_occlusion(fusion, means, image[test], state[test], target[test], list("abc")), "t",
                    tmp_path / "m.png")
    groups = {"g1": {"states": ["a"], "mse_increase_mean": 0.3, "mse_increase_std": 0.1,
                     "headline_mse_increase_mean": 0.2, "headline_mse_increase_std": 0.05},
              "g2": {"states": ["b", "c"], "mse_increase_mean": 0.0, "mse_increase_std": 0.0,
                     "headline_mse_increase_mean": 0.0, "headline_mse_increase_std": 0.0}}
    plot_state_importance({"ranking": ["g1", "g2"], "groups": groups, "baseline_mse": 0.5, "headline_baseline_mse": 0.4,
                           "n_repeats": 3}, "t", tmp_path / "s.png")
    frames = frames_batch()
    plot_saliency(frames, np.random.default_rng(0).normal(size=(2, 36, 44)), ["a", "b"], "t", tmp_path / "i.png")
    for name in ("m", "s", "i"):
        assert (tmp_path / f"{name}.png").stat().st_size > 1000
    assert not list(tmp_path.glob("*.tmp-*"))
