"""Closed-loop rollouts: the scripted policy through the new path reproduces fetch's episodes,
rollouts are deterministic, the Wilson interval is right (the stage on a tiny trained pipeline:
tests/test_pipeline.py)."""

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import tiny_params


def sim_cfg(scene, episodes, **kw):
    base = dict(source="sim", scene=scene, episodes=episodes, max_steps=45, image_size=32, action_noise=0.1, seed=3, camera=None)
    return SimpleNamespace(**{**base, **kw})


@pytest.mark.parametrize("scene", ["kuka", "bridge"])
def test_scripted_policy_through_the_closed_loop_reproduces_fetch(scene):
    from dmlram.sources.scene import Scene
    from dmlram.sources.sim import iter_sim_episodes
    from dmlram.sources.tasks import episode_rng

    cfg = sim_cfg(scene, 5)
    recorded = list(iter_sim_episodes(cfg))
    world = Scene.of(cfg)
    try:
        for i, ep in enumerate(recorded):
            # rendering touches no physics: with or without frames the same episode
            r = world.run_policy(episode_rng(cfg.seed, i), None, images=i == 0)
            assert r.success == ep.info["success"], (scene, i)
            assert r.lift_m == ep.info["lift_m"] and r.place_error_m == ep.info["place_error_m"], (scene, i)
            assert r.completed_plan == ep.info["completed_plan"] and r.steps == len(ep.action)
            assert r.action.tobytes() == ep.action.tobytes(), (scene, i)
            assert (r.steps_to_lift is not None) == r.success
    finally:
        world.close()
    if scene == "kuka":  # seed 3 has a failed grasp among its first episodes: both outcomes are checked
        assert {ep.info["success"] for ep in recorded} == {True, False}


def test_a_callback_policy_drives_the_scene_and_is_deterministic():
    from dmlram.sources.scene import Scene
    from dmlram.sources.tasks import episode_rng

    world = Scene("bridge", 32, 10, 0.1)
    seen = []

    def down_and_close(rgb, state):
        seen.append((rgb.shape, rgb.dtype, state.shape))
        return np.array([0.0, 0.0, -0.01, 0.0, 0.0, 0.0, 0.0 if len(seen) % 10 > 5 else 1.0])

    try:
        a = world.run_policy(episode_rng(0, 1), down_and_close, keep_frames=True)
        b = world.run_policy(episode_rng(0, 1), down_and_close, keep_frames=True)
        other = world.run_policy(episode_rng(0, 2), down_and_close)
    finally:
        world.close()
    assert len(seen) == 30
    assert seen[0] == ((32, 32, 3), np.uint8, (28,))
    assert a.steps == 10 and len(a.frames) == 11  # every observation and the one after the last step
    assert (a.success, a.lift_m, a.place_error_m) == (b.success, b.lift_m, b.place_error_m)
    assert all(np.array_equal(x, y) for x, y in zip(a.frames, b.frames))
    assert a.place_error_m != other.place_error_m  # another episode's initial conditions


def test_wilson_interval():
    from dmlram.analysis.rollout.stats import wilson_interval

    assert wilson_interval(0, 0) == (0.0, 1.0)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and math.isclose(hi, 1.959964 ** 2 / (10 + 1.959964 ** 2), rel_tol=1e-6)  # 0.2775
    lo, hi = wilson_interval(5, 10)
    assert math.isclose(lo, 0.2366, abs_tol=1e-4) and math.isclose(hi, 0.7634, abs_tol=1e-4)
    for n in (1, 7, 40):
        for k in range(n + 1):
            lo, hi = wilson_interval(k, n)
            assert 0 <= lo <= k / n <= hi <= 1
            mlo, mhi = wilson_interval(n - k, n)
            assert math.isclose(lo, 1 - mhi, abs_tol=1e-12) and math.isclose(hi, 1 - mlo, abs_tol=1e-12)
    assert np.diff(wilson_interval(7, 10)) > np.diff(wilson_interval(70, 100))
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_gripper_threshold_and_summary():
    from dmlram.analysis.rollout.policies import to_command
    from dmlram.analysis.rollout.stats import summarize

    assert to_command([0.01, 0, 0, 0, 0, 0, 0.7])[6] == 1.0 and to_command([0, 0, 0, 0, 0, 0, 0.49])[6] == 0.0
    assert to_command([0.01, 0, 0, 0, 0, 0, 0.5])[0] == 0.01
    rows = [{"source_id": f"s{i}", "success": s, "steps_to_success": t, "final_distance_m": d, "recorded_success": s}
            for i, (s, t, d) in enumerate([(True, 20, 0.01), (False, None, 0.2), (True, 24, 0.03)])]
    out = summarize(rows)
    assert out["successes"] == 2 and out["success_rate"] == round(2 / 3, 4) and out["mean_steps_to_success"] == 22
    assert out["final_distance_m"]["median"] == 0.03 and out["reproduces_recorded"] and out["mismatches"] == []


def test_a_scripted_replay_that_misses_the_recorded_outcome_stops_the_stage():
    from dmlram.analysis.rollout.stats import check_scripted, summarize
    from dmlram.core.errors import ContractError

    rows = [{"source_id": f"s{i}", "success": s, "steps_to_success": None, "final_distance_m": 0.1, "recorded_success": r}
            for i, (s, r) in enumerate([(True, True), (False, True), (False, False)])]
    with pytest.raises(ContractError, match=r"d: replaying the scripted policy .* on 1 of 3 test episodes \(s1\).*fetch@d"):
        check_scripted("d", summarize(rows))
    check_scripted("d", summarize([{**r, "recorded_success": r["success"]} for r in rows]))  # reproduced: silent


def test_mcnemar_pairs_policies_on_the_same_conditions():
    from dmlram.analysis.rollout.stats import mcnemar

    def rows(successes):
        return [{"source_id": f"s{i}", "success": bool(s)} for i, s in enumerate(successes)]

    a, b = rows([1] * 9 + [0] * 3 + [1] * 8), rows([0] * 9 + [0] * 3 + [1] * 8)
    out = mcnemar(a, b)
    assert (out["both"], out["only_first"], out["only_second"], out["neither"]) == (8, 9, 0, 3)
    assert out["mcnemar_exact_p"] == round(2 * 0.5 ** 9, 4) and out["success_difference"] == 0.45
    assert mcnemar(a, a)["mcnemar_exact_p"] == 1.0  # no discordant episode: no evidence either way
    assert mcnemar(a, list(reversed(b)))["episodes"] == 20  # matched by source_id, not by position


def test_a_non_sim_dataset_gets_files_saying_rollouts_are_not_available(tmp_path):
    from dmlram.analysis.rollout.closed_loop import write_unavailable

    write_unavailable("bridge_debug", "rlds", tmp_path / "r.json", tmp_path / "r.png")
    out = json.loads((tmp_path / "r.json").read_text())["bridge_debug"]
    assert out["available"] is False and "sim" in out["reason"]
    assert (tmp_path / "r.png").stat().st_size > 1000


def test_stale_data_are_refused(tmp_path, monkeypatch):
    """Test episodes map through meta.json's source_id; data fetched with another seed stop the stage."""
    from dmlram.analysis.rollout.conditions import held_out_episodes
    from dmlram.core.errors import ContractError

    monkeypatch.chdir(tmp_path)
    import pyarrow as pa
    import pyarrow.parquet as pq

    Path("data/windows/d").mkdir(parents=True)
    Path("data/raw/d").mkdir(parents=True)
    pq.write_table(pa.table({"episode": [0, 0, 1, 2], "split": ["train", "train", "test", "test"]}),
                   "data/windows/d/part-00000.parquet")
    Path("data/windows/d/parts.json").write_text('[{"file": "part-00000.parquet", "rows": 4}]')
    Path("data/windows/d/norm.json").write_text("{}")
    # episode 1 of the dataset is fetch's index 3: index 1 was dropped
    info = [{"episode": 0, "source_id": "bridge-0-0", "success": True},
            {"episode": 1, "source_id": "bridge-0-3", "success": False},
            {"episode": 2, "source_id": "bridge-0-4", "success": True}]
    Path("data/raw/d/meta.json").write_text(json.dumps({"source": "sim", "image_shape": [32, 32, 3], "camera": "moving",
                                                        "episode_info": info}))
    eps = held_out_episodes("data/raw/d", "data/windows/d", sim_cfg("bridge", 5, seed=0))
    assert [(e.episode, e.index, e.recorded_success) for e in eps] == [(1, 3, False), (2, 4, True)]
    with pytest.raises(ContractError, match="seed"):
        held_out_episodes("data/raw/d", "data/windows/d", sim_cfg("bridge", 5, seed=1))
    with pytest.raises(ContractError, match="px"):
        held_out_episodes("data/raw/d", "data/windows/d", sim_cfg("bridge", 5, seed=0, image_size=64))
    with pytest.raises(ContractError, match="camera 'moving', params say 'close'"):
        held_out_episodes("data/raw/d", "data/windows/d", sim_cfg("bridge", 5, seed=0, camera="close"))


def test_rollouts_in_chunks_bound_the_worlds_and_give_the_same_results(monkeypatch):
    """Memory holds (policies x chunk) PyBullet worlds, not one per test episode: the results
    do not depend on how many run together."""
    from dmlram.analysis.rollout import closed_loop
    from dmlram.analysis.rollout.conditions import InitialCondition
    from dmlram.sources import scene as sim

    cfg = sim_cfg("bridge", 3, max_steps=20)
    episodes = [InitialCondition(i, f"bridge-3-{i}", i, 3, True) for i in range(3)]
    alive, most = [0], [0]
    original_init, original_close = sim.Scene.__init__, sim.Scene.close

    def counted_init(self, *args, **kw):
        original_init(self, *args, **kw)
        alive[0] += 1
        most[0] = max(most[0], alive[0])

    def counted_close(self):
        alive[0] -= 1
        original_close(self)

    monkeypatch.setattr(sim.Scene, "__init__", counted_init)
    monkeypatch.setattr(sim.Scene, "close", counted_close)
    together, _, _ = closed_loop.run_rollouts(cfg, episodes, {"scripted": None}, chunk=3, workers=1)
    assert most[0] == 3
    most[0] = 0
    chunked, _, _ = closed_loop.run_rollouts(cfg, episodes, {"scripted": None}, chunk=2, workers=1)
    assert most[0] == 2 and alive[0] == 0
    assert chunked == together and len(chunked["scripted"]) == 3
    # the chunks in two forked workers (the worlds are counted there, not here): the same results
    most[0] = 0
    in_workers, _, _ = closed_loop.run_rollouts(cfg, episodes, {"scripted": None}, chunk=2, workers=2)
    assert in_workers == together and most[0] == 0


class _Replay:
    """Plays each episode's recorded actions back, step by step: through the lockstep path it must
    reach the recorded outcome, success included."""

    needs_images, embedder = False, None

    def __init__(self, actions: list[np.ndarray]):
        self.actions = actions

    def reset(self, episodes: int) -> None:
        self.step = [0] * episodes

    def __call__(self, which, rgbs, states):
        out = []
        for e in which:
            out.append(self.actions[e][self.step[e]] if self.step[e] < len(self.actions[e]) else None)
            self.step[e] += 1
        return out


class _Still(_Replay):
    """Holds the arm still with the gripper open: never lifts anything."""

    def __call__(self, which, rgbs, states):
        return [np.array([0, 0, 0, 0, 0, 0, 1.0]) for _ in which]


def test_the_multi_world_path_reaches_successes_where_they_occur():
    """Policies stepped together in one lockstep (two learned-style policies, four episodes
    each) keep every world with its own policy and episode: replaying the recorded actions
    succeeds exactly where the scripted run did (successes do occur here), a still arm never.
    (The replay's final distances differ from the recorded ones by millimetres to centimetres:
    an episode records its actions as float32 after playing them in float64, and contact physics
    amplifies the rounding; success is what is compared.)"""
    from dmlram.analysis.rollout.closed_loop import run_rollouts
    from dmlram.analysis.rollout.conditions import InitialCondition
    from dmlram.sources.sim import iter_sim_episodes

    cfg = sim_cfg("kuka", 4)
    recorded = list(iter_sim_episodes(cfg))
    episodes = [InitialCondition(i, f"kuka-3-{i}", i, 3, bool(ep.info["success"])) for i, ep in enumerate(recorded)]
    replay = _Replay([ep.action for ep in recorded])
    results, _, _ = run_rollouts(cfg, episodes, {"scripted": None, "still": _Still([]), "replay": replay}, chunk=4)
    expected = [bool(ep.info["success"]) for ep in recorded]
    assert any(expected) and not all(expected)  # both outcomes occur among these episodes
    assert [r["success"] for r in results["scripted"]] == expected
    assert [r["success"] for r in results["replay"]] == expected
    assert not any(r["success"] for r in results["still"])


def test_mcnemar_power_is_what_simulated_runs_of_the_test_reject():
    """The exact power at an effect agrees with simulated runs of McNemar's exact test, and
    the conditions it asks for reach 80%."""
    import numpy as np
    from scipy.stats import binomtest

    from dmlram.analysis.rollout.stats import conditions_for_power, mcnemar_power

    rng = np.random.default_rng(0)
    p_first, p_second, n = 0.25, 0.05, 40
    draws = rng.multinomial(n, [p_first, p_second, 1 - p_first - p_second], size=3000)
    rejected = np.mean([binomtest(a, a + b, 0.5).pvalue < 0.05 if a + b else False for a, b, _ in draws])
    assert abs(mcnemar_power(p_first, p_second, n) - rejected) < 0.03
    needed = conditions_for_power(p_first, p_second)
    assert mcnemar_power(p_first, p_second, needed) >= 0.8 > mcnemar_power(p_first, p_second, needed // 2)


def test_the_closed_loop_reports_power_for_the_stated_design_not_the_observed_effect():
    """Post-hoc power says nothing the p-value does not: each comparison carries the power of the
    design stated before the run (+0.30, the other alone 5%) at its number of conditions."""
    from dmlram.analysis.rollout.stats import DESIGN_AGAINST, DESIGN_EFFECT, conditions_for_power, mcnemar, mcnemar_power

    a = [{"source_id": str(i), "success": i < 12} for i in range(30)]
    b = [{"source_id": str(i), "success": i < 4} for i in range(30)]
    out = mcnemar(a, b)
    assert "power_at_observed" not in out
    assert out["design"]["power"] == round(mcnemar_power(DESIGN_EFFECT + DESIGN_AGAINST, DESIGN_AGAINST, 30), 3)
    assert out["design"]["conditions_for_80pct_power"] == conditions_for_power(DESIGN_EFFECT + DESIGN_AGAINST, DESIGN_AGAINST)
    assert mcnemar(b, a)["design"] == out["design"]  # the design does not depend on what the run saw


def _row(sid, outcome, closest=(0.01, 0.2)):
    return {"source_id": sid, "success": outcome == "named", "outcome": outcome, "closest_m": list(closest),
            "steps_to_success": 5 if outcome == "named" else None, "final_distance_m": 0.1}


def test_the_grounding_summary_counts_which_object_was_lifted_and_the_swap_says_if_it_followed():
    from dmlram.analysis.rollout.closed_loop import swap_followed
    from dmlram.analysis.rollout.stats import summarize

    rows = [_row("a", "named"), _row("b", "other", (0.2, 0.01)), _row("c", "nothing", (0.05, 0.07))]
    s = summarize(rows)
    assert s["outcomes"] == {"named": 1, "other": 1, "nothing": 1} and s["successes"] == 1
    assert s["closest_m_median"] == {"named": 0.05, "other": 0.07}
    # per condition, with each object named: a follower lifts the named one both times; a policy
    # that always takes the same object lifts the named one once and the other once
    plain = [_row("a", "named"), _row("b", "named"), _row("c", "nothing"), _row("d", "other")]
    swapped = [_row("a", "named"), _row("b", "other"), _row("c", "named"), _row("d", "other")]
    w = swap_followed(plain, swapped)
    assert (w["conditions"], w["follows_instruction"], w["same_object"], w["neither"]) == (4, 1, 1, 2)


def test_the_blind_control_gets_an_instruction_that_does_not_depend_on_its_batch():
    """The blind instruction is a function of the episode's own: the same whichever episodes are
    stepped beside it, drawn from the scene's vocabulary, and not always the episode's own."""
    from dmlram.analysis.rollout.policies import Blind
    from dmlram.sources.tasks import instruction_vocabulary

    said = []
    inner = SimpleNamespace(needs_images=True, embedder=None, instruct=lambda texts: said.append(list(texts)))
    vocabulary = instruction_vocabulary("bridge")
    blind = Blind(inner, vocabulary)
    mine = vocabulary[:6]
    blind.instruct(mine)
    blind.instruct(mine[2:4])
    assert said[0][2:4] == said[1] and set(said[0]) <= set(vocabulary)
    assert sum(a != b for a, b in zip(said[0], mine)) >= 4


def test_the_privileged_mlp_head_learns_saves_as_the_same_bytes_and_predicts_each_row_whatever_its_batch(tmp_path):
    """privileged.regressor's `mlp`: it fits a smooth map, two fits write the same file, the file
    (no optimiser state, no type outside skops' trusted ones) predicts what was fitted, and each
    row's prediction does not depend on the rows beside it."""
    from dmlram.core.params import validate_params
    from dmlram.models.privileged import make_controller
    from dmlram.models.state import load_estimator, predict_in_order, save_estimator

    params = validate_params(tiny_params(**{"privileged.mlp.hidden": [32], "privileged.mlp.max_iter": 200}))
    x = np.random.default_rng(0).normal(size=(600, 6)).astype(np.float32)
    y = np.stack([2 * x[:, 0] - x[:, 1], np.tanh(x[:, 2] * x[:, 3])], 1).astype(np.float32)
    fitted = make_controller("mlp", params, 0).fit(x, y)
    assert ((fitted.predict(x) - y) ** 2).mean() < 0.1 * y.var(0).mean()
    assert fitted[-1]._optimizer is None
    save_estimator(fitted, tmp_path / "a.skops")
    save_estimator(make_controller("mlp", params, 0).fit(x, y), tmp_path / "b.skops")
    assert (tmp_path / "a.skops").read_bytes() == (tmp_path / "b.skops").read_bytes()
    np.testing.assert_array_equal(load_estimator(tmp_path / "a.skops").predict(x), fitted.predict(x))
    # the closed loop's prediction: a row's action the same whichever rows share its batch (a
    # plain batched predict is not: gemv for one row, gemm for several)
    every = predict_in_order(fitted, x[:50])
    for i in (0, 7, 49):
        assert np.array_equal(predict_in_order(fitted, x[[i]])[0], every[i])
        assert np.array_equal(predict_in_order(fitted, x[[i, 3, 11]])[0], every[i])
    assert predict_in_order(fitted, x[:0]).shape == (0, 2)
    assert params.controller(params.dataset("tiny")) == "mlp"  # the tiny scene is bridge's (tests/conftest.py)
    assert validate_params(tiny_params(**{"privileged.regressor": {}})).controller(params.dataset("tiny")) == "rf"
    # a scene left out, or recorded data (no scene): the headline's state regressor
    sgd = validate_params(tiny_params(**{"state.compare": ["rf", "sgd"], "state.regressor": "sgd"}))
    assert sgd.controller(SimpleNamespace(scene="kuka")) == "sgd" == sgd.controller(SimpleNamespace(source="rlds"))


def test_privileged_regressor_names_a_scene_the_project_has():
    from dmlram.core.errors import ParamsError
    from dmlram.core.params import validate_params

    with pytest.raises(ParamsError, match="privileged.regressor.brige: no such scene; the scenes are"):
        validate_params(tiny_params(**{"privileged.regressor": {"brige": "mlp"}}))


def test_the_privileged_control_reads_each_rows_task_and_refuses_data_without_it(tmp_path):
    from dmlram.core.errors import ContractError
    from dmlram.models.privileged import TASK_NAMES, task_rows

    info = [{"episode": e, "task": [float(e)] * len(TASK_NAMES)} for e in (0, 1)]
    (tmp_path / "meta.json").write_text(json.dumps({"source": "sim", "episode_info": info, "parts": []}))
    rows = task_rows(tmp_path, np.array([1, 1, 0]))
    assert rows.shape == (3, len(TASK_NAMES)) and rows[:, 0].tolist() == [1.0, 1.0, 0.0]
    (tmp_path / "meta.json").write_text(json.dumps({"source": "sim", "episode_info": [{"episode": 0}], "parts": []}))
    with pytest.raises(ContractError, match=r"no task features for episodes \[0\]"):
        task_rows(tmp_path, np.array([0]))
    (tmp_path / "meta.json").write_text(json.dumps({"source": "rlds", "episode_info": [], "parts": []}))
    with pytest.raises(ContractError, match="sim only"):
        task_rows(tmp_path, np.array([0]))
