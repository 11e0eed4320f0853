"""Perceive, then act: the perception head on the frozen maps (dmlram.models.perception), its
policy in front of the privileged control, and the rendered layouts it is taught on (the stage on
a tiny trained pipeline: tests/test_pipeline.py)."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from dmlram.models.perception import PerceptionNet, errors_cm, fit_perception, split_layouts

HP = SimpleNamespace(keypoints=4, width=8, lr=3e-3, weight_decay=0.0, epochs=40, patience=40, batch_size=64)


def _two_blobs(n: int, rng):
    """Maps of 2 channels (a red and a green detector) holding one blob each at random cells, an
    instruction naming one (one-hot), and as task features the named blob's cell (x, y) in the
    object's and the target's columns (the others constant)."""
    maps = np.zeros((n, 2, 8, 8), np.float16)
    cells = rng.integers(0, 8, (n, 2, 2))
    named = rng.integers(0, 2, n)
    for i in range(n):
        for c in range(2):
            maps[i, c, cells[i, c, 0], cells[i, c, 1]] = 4.0
    xy = cells[np.arange(n), named][:, ::-1].astype(np.float32) / 8  # (column, row): x, y
    task = np.hstack([xy, np.zeros((n, 3), np.float32), xy])
    return maps, np.eye(2, dtype=np.float32)[named], task


def _fit(with_text: bool) -> float:
    maps, text, task = _two_blobs(400, np.random.default_rng(0))
    _, report = fit_perception(maps, task, text if with_text else None, np.arange(len(maps)), HP, seed=0)
    return report["named_object_xy_error_cm"]["mean"] / report["train_mean_object_xy_error_cm"]


def test_film_on_the_maps_lets_the_instruction_say_which_blob_to_locate():
    """Two blobs, the instruction names one, the task is where the named one is: with FiLM on its
    maps the head locates it on held-out layouts; without the instruction it cannot tell which
    (at best halfway between the two, about as far off as the mean)."""
    with_text, without = _fit(True), _fit(False)
    assert with_text < 0.2 and without > 0.5, (with_text, without)


def test_the_film_shift_moves_the_keypoints():
    """FiLM's scale and shift act before the ReLU: with the scale at zero, a shift alone moves
    the keypoints (after a nonlinearity a spatial softmax would ignore a constant)."""
    torch.manual_seed(0)
    net = PerceptionNet(channels=2, map_hw=(8, 8), text_dim=2, out_dim=7, keypoints=3, width=4).eval()
    with torch.no_grad():
        net.film.weight.zero_()
        net.film.bias.zero_()
        net.film.weight[4:, 0] = -3.0  # text (1, 0): every channel shifted down by 3; (0, 1): no shift
    maps = torch.from_numpy(_two_blobs(2, np.random.default_rng(1))[0])
    a, b = net(maps, torch.tensor([[1.0, 0.0]] * 2)), net(maps, torch.tensor([[0.0, 1.0]] * 2))
    assert not torch.allclose(a, b, atol=1e-4)


def test_the_saved_head_estimates_as_the_fitted_one_in_the_scene_s_units(tmp_path):
    maps, text, task = _two_blobs(60, np.random.default_rng(2))
    net, report = fit_perception(maps, task, text, np.arange(60) // 2, HP.__class__(**{**vars(HP), "epochs": 2}), seed=0)
    assert report["layouts"] == 30 and report["val_layouts"] == 3 and report["epochs_run"] == 2
    net.save(tmp_path / "p.safetensors", {"camera": "wrist"})
    again, info = PerceptionNet.load(tmp_path / "p.safetensors")
    assert info == {"camera": "wrist"}
    np.testing.assert_array_equal(net.estimate(maps, text), again.estimate(maps, text))
    # standardised targets inside, the scene's units out: the mean estimate is near the train mean
    assert np.abs(again.estimate(maps, text).mean(0) - task.mean(0)).max() < 0.5


def test_the_val_layouts_keep_both_namings_of_a_layout_together():
    layout = np.repeat(np.arange(50), 2)
    val = split_layouts(layout, seed=3)
    assert val.sum() == 10 and all(val[2 * k] == val[2 * k + 1] for k in range(50))
    assert (split_layouts(layout, seed=3) == val).all()


def test_the_errors_are_in_cm_beside_the_train_mean_s():
    truth = np.zeros((4, 7), np.float32)
    est = truth.copy()
    est[:, 0] = 0.03  # 3 cm off in x
    out = errors_cm(est, truth, train_mean=np.full(7, 0.04, np.float32))
    assert out["named_object_xy_error_cm"] == {"median": 3.0, "mean": 3.0, "within_2cm": 0.0}
    assert out["train_mean_object_xy_error_cm"] == pytest.approx(5.66, abs=0.01)
    assert out["target_xy_error_cm"]["mean"] == 0.0


def test_layouts_are_rendered_with_each_object_named_and_the_scene_s_task_features():
    """Each bridge layout twice, the other object named the second time (the same frame, another
    instruction and task); a layout's first frame does not depend on what else is rendered, nor
    where it is embedded."""
    from dmlram.core.params import SimData
    from dmlram.sources.layouts import render_layouts

    cfg = SimData(source="sim", scene="bridge", episodes=4, max_steps=5, image_size=32, action_noise=0.1, seed=0,
                  camera="wrist")
    out = render_layouts(cfg, 3)
    assert out["frames"].shape == (6, 32, 32, 3) and out["task"].shape == (6, 7) and list(out["layout"]) == [0, 0, 1, 1, 2, 2]
    assert (out["frames"][0] == out["frames"][1]).all() and out["instruction"][0] != out["instruction"][1]
    assert not np.allclose(out["task"][0, :2], out["task"][1, :2]) and np.allclose(out["task"][0, 5:], out["task"][1, 5:])
    again = render_layouts(cfg, 2, embed=lambda frames: frames.mean(axis=(1, 2, 3)))  # embedded where rendered
    np.testing.assert_array_equal(again["frames"], out["frames"][:4].mean(axis=(1, 2, 3)))
    np.testing.assert_array_equal(again["task"], out["task"][:4])


class _Net:
    """A perception head's interface that 'estimates' each frame's mean pixel and the instruction's length."""

    film = True
    config = {"out_dim": 7}

    def estimate(self, maps, text):
        return np.hstack([maps, text, np.zeros((len(maps), 5))]).astype(np.float32)


class _Maps:
    def maps(self, rgbs):
        return np.asarray(rgbs, np.float32).mean(axis=(1, 2, 3))[:, None]


class _Text:
    def embed(self, texts):
        return np.array([[len(t)] for t in texts], np.float32)


class _Controller:
    """What PerceivedPolicy drives: the privileged control's `task` rows, recorded at every step."""

    def __init__(self):
        self.seen = []

    def reset(self, episodes):
        self.task = None

    def brief(self, task):
        self.task = np.array(task, np.float32)

    def __call__(self, which, rgbs, states):
        self.seen.append({i: self.task[i].copy() for i in which})
        return [np.array([0, 0, 0.0, 0, 0, 0, 1.0]) for _ in which]


def test_the_perceived_policy_acts_on_its_estimate_from_each_episode_s_first_frame_never_on_the_truth():
    """In the closed loop each episode's task row is the head's estimate from that episode's own
    first frame and instruction (the true features run_lockstep `brief`s are ignored), and only
    the first frame is rendered."""
    from dmlram.analysis.rollout.policies import PerceivedPolicy
    from dmlram.sources.lockstep import FIRST_FRAME, run_lockstep
    from dmlram.sources.scene import Scene
    from dmlram.sources.tasks import episode_rng

    rendered = []

    class Spy(PerceivedPolicy):
        def __call__(self, which, rgbs, states):
            rendered.append([rgb is not None for rgb in rgbs])
            return super().__call__(which, rgbs, states)

    controller = _Controller()
    policy = Spy(controller, _Net(), _Maps(), _Text(), camera="wrist")
    scenes = [Scene("bridge", 32, 4, 0.1, "wrist") for _ in range(3)]
    try:
        policy.reset(3)
        out = run_lockstep(scenes, [episode_rng(0, k) for k in (5, 6, 7)], policy, images=FIRST_FRAME,
                           keep_frames=[True] * 3)
    finally:
        for s in scenes:
            s.close()
    assert rendered[0] == [True] * 3 and all(not any(step) for step in rendered[1:]) and len(rendered) == 4
    for i, r in enumerate(out):
        expected = [np.asarray(r.frames[0], np.float32).mean(), len(r.instruction), 0, 0, 0, 0, 0]
        assert all(np.allclose(step[i], expected) for step in controller.seen), i
