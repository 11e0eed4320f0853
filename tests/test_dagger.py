"""DAgger's parts: the corrective expert that labels any state, the closed loop that records its
labels and mixes its actions in, and the rounds' own initial conditions."""

from types import SimpleNamespace

import numpy as np
import pytest

from dmlram.analysis.rollout.conditions import FRESH_OFFSET as FRESH  # fresh conditions: no demonstration saw them
from dmlram.core.errors import ContractError
from dmlram.sources.expert import CorrectiveExpert
from dmlram.sources.lockstep import run_lockstep
from dmlram.sources.robots import LIFT_SUCCESS_M
from dmlram.sources.scene import Scene
from dmlram.sources.tasks import episode_rng


def expert_run(scene: Scene, index: int, shaken_steps: int = 0, shake: float = 0.0) -> float:
    """The expert as the policy from sim episode `index`, its first `shaken_steps` actions pushed
    off by noise (a learner's mistakes): the most the named object rose while held."""
    scene.start_episode(episode_rng(0, index))
    expert, rng, most = CorrectiveExpert(scene, scene.obj), np.random.default_rng(index), 0.0
    for t in range(scene.max_steps):
        action = expert.label()
        if t < shaken_steps:
            action = action + np.r_[rng.normal(0, shake, 3), np.zeros(4)]
        lift = scene.apply_action(action)
        if scene.gripper_cmd < 0.5:
            most = max(most, lift)
    return most


@pytest.mark.parametrize("name", ["kuka", "bridge"])
def test_the_corrective_expert_lifts_from_its_own_states_and_from_states_a_learner_pushed_off(name):
    scene = Scene(name, 32, 40, 0.1)
    try:
        own = [expert_run(scene, FRESH + k) > LIFT_SUCCESS_M for k in range(4)]
        pushed = [expert_run(scene, FRESH + k, shaken_steps=15, shake=0.01) > LIFT_SUCCESS_M for k in range(4)]
    finally:
        scene.close()
    # on the first 30 of the default's fresh conditions (these 4 are the first of them) the scripted policy
    # lifts in 23 (kuka) and 30 (bridge), the expert in 28 and 30 (bench/results/dagger-curve-amd-epyc.json)
    assert sum(own) >= 3 and sum(pushed) >= 3, (own, pushed)


def test_a_tried_grasp_leaves_the_world_and_what_the_robot_measures_as_they_were():
    """The expert tries a grasp on a saved copy of the world: afterwards the episode goes on
    exactly as without the try, and the state a policy reads is the one measured before it."""
    tried, untouched = Scene("kuka", 32, 40, 0.1), Scene("kuka", 32, 40, 0.1)
    try:
        for scene in (tried, untouched):
            scene.start_episode(episode_rng(0, 3))
        expert = CorrectiveExpert(tried, tried.obj)
        for _ in range(14):  # down to the block
            action = expert.label()
            tried.apply_action(action)
            untouched.apply_action(action)
        close, up = np.r_[np.zeros(6), 0.0], np.r_[0, 0, 0.03, 0, 0, 0, 0.0]
        assert tried.try_actions([close] * 5 + [up] * 5) > LIFT_SUCCESS_M  # the try lifted the block...
        assert tried.lift() == untouched.lift() < 0.01  # ...and put it back
        assert np.array_equal(tried.state(), untouched.state())  # what the robot measured before the try
        assert np.array_equal(tried.ee_target, untouched.ee_target) and tried.gripper_cmd == untouched.gripper_cmd
        for _ in range(8):
            tried.apply_action(close)
            untouched.apply_action(close)
        assert np.array_equal(tried.state(), untouched.state())  # and the physics goes on as if untried
    finally:
        tried.close()
        untouched.close()


def test_the_closed_loop_records_the_expert_s_labels_and_plays_them_at_the_share_asked():
    still = np.r_[np.zeros(6), 1.0]

    def stand_still(which, rgbs, states):
        return [still.copy() for _ in which]

    def rollouts(share):
        scenes = [Scene("bridge", 32, 12, 0.1) for _ in range(2)]
        try:
            return run_lockstep(scenes, [episode_rng(0, FRESH + k) for k in range(2)], stand_still, images=False,
                                label=True, expert_share=share)
        finally:
            for scene in scenes:
                scene.close()

    for r in rollouts(0.0):  # the policy's actions played, the expert's recorded beside them
        assert r.labels.shape == (12, 7) and (r.action == still).all()
        assert np.abs(r.labels[0, :3]).max() > 0.01  # the expert would have moved toward the object
    for r in rollouts(1.0):  # every step the expert's
        assert np.array_equal(r.action, r.labels)
    mixed = rollouts(0.5)
    played = np.concatenate([(r.action == r.labels).all(axis=1) for r in mixed])
    assert 0 < played.sum() < len(played)
    assert all(np.array_equal(a.action, b.action) for a, b in zip(mixed, rollouts(0.5)))  # the same steps mixed again
    scene = Scene("bridge", 32, 12, 0.1)
    try:
        assert run_lockstep([scene], [episode_rng(0, FRESH)], stand_still, images=False)[0].labels is None
    finally:
        scene.close()


def test_each_dagger_round_starts_from_conditions_no_fetch_and_no_evaluation_uses():
    from dmlram.analysis.rollout.conditions import fresh_conditions
    from dmlram.analysis.rollout.dagger import DAGGER_OFFSET, round_conditions

    cfg = SimpleNamespace(scene="kuka", seed=0, episodes=60)
    rounds = [{c.index for c in round_conditions(cfg, r, 30)} for r in (1, 2, 3)]
    assert all(len(r) == 30 for r in rounds) and not (rounds[0] & rounds[1] or rounds[1] & rounds[2])
    used = set().union(*rounds)
    assert min(used) >= DAGGER_OFFSET > cfg.episodes
    assert not used & {c.index for c in fresh_conditions(cfg, 10_000)}
    with pytest.raises(ContractError, match="DAgger"):
        round_conditions(SimpleNamespace(scene="kuka", seed=0, episodes=DAGGER_OFFSET + 1), 1, 30)


def test_the_validation_conditions_lie_between_the_fresh_ones_and_the_perception_layouts():
    """At rollout.fresh_conditions' largest value, the conditions bench/ chooses on never are
    fresh conditions (which report the choice) nor layouts perception is taught on."""
    from dmlram.analysis.rollout.conditions import VALIDATION_OFFSET, fresh_conditions
    from dmlram.core.params import RolloutParams
    from dmlram.sources.layouts import LAYOUT_OFFSET

    most = RolloutParams.model_fields["fresh_conditions"].metadata[-1].le
    cfg = SimpleNamespace(scene="kuka", seed=0, episodes=60)
    fresh = [c.index for c in fresh_conditions(cfg, most)]
    validation = [c.index for c in fresh_conditions(cfg, most, VALIDATION_OFFSET)]
    assert fresh[0] == FRESH and fresh[-1] < validation[0] == VALIDATION_OFFSET and validation[-1] < LAYOUT_OFFSET


def test_the_spatial_learner_appends_each_visited_episode_as_train_windows_of_its_own():
    """Visited steps become windows: frames t-2..t padded at the episode's start as the window
    stage pads them (the new maps after the dataset's), the expert's label standardised as the
    target, the state window the policy acted on, the episode's instruction, split train."""
    from dmlram.analysis.rollout.dagger import SpatialLearner
    from dmlram.data.language import WindowInstructions
    from dmlram.data.windows import Windows

    n, a = 4, 7
    norm = {"action_mean": [1.0] * a, "action_std": [2.0] * a}
    windows = Windows(episode=np.array([0, 0, 1, 1]), step=np.array([0, 1, 0, 1]),
                      split=np.array(["train", "train", "val", "val"], dtype=object), fold=np.zeros(n, np.int64),
                      frame_rows=np.array([[0, 0, 0], [0, 0, 1], [2, 2, 2], [2, 2, 3]]), state=np.zeros((n, 2), np.float32),
                      target=np.zeros((n, a), np.float32), prev_action=np.zeros((n, a), np.float32),
                      action=np.zeros((n, a), np.float32), norm=norm)
    table = SimpleNamespace(ids_of=lambda texts: np.array([{"pick red": 0, "pick blue": 1}[t] for t in texts]))
    learner = SpatialLearner(None, np.zeros((n, 1, 2, 2), np.float16), windows, None, None, 0,
                             (table, WindowInstructions(np.zeros(n, np.int64), np.eye(2, dtype=np.float32))))
    visited = [[(np.full((1, 2, 2), 10 + t, np.float16), np.full(2, t, np.float32)) for t in range(3)],
               [(np.full((1, 2, 2), 20 + t, np.float16), np.full(2, -t, np.float32)) for t in range(2)]]
    labels = [np.full((3, a), 3.0, np.float32), np.full((2, a), 5.0, np.float32)]
    rollouts = [SimpleNamespace(labels=lab, instruction=text) for lab, text in zip(labels, ["pick blue", "pick red"])]
    assert learner.add(visited, rollouts) == 5
    w = learner.windows
    assert len(w) == n + 5 and list(w.split[n:]) == ["train"] * 5 and learner.demonstration_rows == 2
    assert w.frame_rows[n:].tolist() == [[4, 4, 4], [4, 4, 5], [4, 5, 6], [7, 7, 7], [7, 7, 8]]
    assert learner.maps[w.frame_rows[n:, -1], 0, 0, 0].tolist() == [10, 11, 12, 20, 21]  # each window's own frame last
    assert np.allclose(w.target[n:], np.r_[[1.0] * 3, [2.0] * 2][:, None])  # (label - mean) / std
    assert w.state[n:, 0].tolist() == [0, 1, 2, 0, -1] and len(set(w.episode[n:3 + n])) == 1
    assert set(w.episode[n:]).isdisjoint(w.episode[:n]) and w.step[n:].tolist() == [0, 1, 2, 0, 1]
    assert learner.instruction.take(np.arange(n, n + 5))[:, 1].tolist() == [1, 1, 1, 0, 0]  # "pick blue" is id 1
