"""evaluate's numbers on synthetic predictions: the pretraining ablation, the compact summary,
constant action dimensions."""

import numpy as np
import pytest

from dmlram.data.windows import Windows
from dmlram.evaluation.report import compact_summary, evaluate_dataset, tables_markdown

NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]


def synthetic_windows(episodes=20, steps=10, seed=0) -> Windows:
    rng = np.random.default_rng(seed)
    n = episodes * steps
    episode = np.repeat(np.arange(episodes), steps).astype(np.int32)
    split = np.where(episode < 12, "train", np.where(episode < 14, "val", "test"))
    target = rng.normal(size=(n, len(NAMES))).astype(np.float32)
    target[:, 3] = 0.0  # droll never moves
    return Windows(episode=episode, step=np.tile(np.arange(steps), episodes).astype(np.int32), split=split,
                   fold=np.where(split == "train", episode % 3, -1).astype(np.int32),
                   frame_rows=np.zeros((n, 3), np.int64), state=np.zeros((n, 3), np.float32), target=target,
                   prev_action=np.zeros_like(target), action=target.copy(),
                   norm={"action_std": [1.0] * 7, "action_mean": [0.0] * 7, "action_names": NAMES,
                         "constant_action_dims": ["droll"]})


def noisy(target, scale, seed):
    return target + np.random.default_rng(seed).normal(scale=scale, size=target.shape).astype(np.float32)


def test_pretraining_ablation_pairs_each_architecture_with_its_random_twin():
    w = synthetic_windows()
    t = w.target
    preds = {"image": {"efficientnet": noisy(t, 0.3, 1), "efficientnet_random": noisy(t, 1.0, 2), "resnet": noisy(t, 0.5, 3)},
             "state": {"rf": noisy(t, 0.6, 4)},
             "fusion": {"efficientnet+rf": noisy(t, 0.2, 5), "efficientnet_random+rf": noisy(t, 0.2, 5),
                        "resnet+rf": noisy(t, 0.4, 7)}}
    weights = {"efficientnet": "imagenet", "efficientnet_random": "random", "resnet": "random"}
    result = evaluate_dataset(w, preds, weights=weights, headline=("resnet", "rf"), n_boot=200, ci=0.95, seed=0)
    ablation = result["pretraining"]
    assert set(ablation) == {"efficientnet"}  # resnet has no random twin here
    image, fused = ablation["efficientnet"]["image"], ablation["efficientnet"]["fusion with rf"]
    assert image["pretraining_helps"] and image["pretrained_minus_random"] < 0
    assert image["ci95"][0] <= image["pretrained_minus_random"] <= image["ci95"][1]
    assert not fused["pretraining_helps"] and not fused["pretraining_hurts"]  # identical predictions: no difference
    tables = tables_markdown({"d": result}, {"d": "bridge"}, {"tables": {}})
    assert "### Does pre-training help?" in tables and "| efficientnet | image |" in tables and "| helps |" in tables
    assert "droll never vary on the train split yet are in every average" in tables
    assert result["action_dims"]["constant_on_train"] == ["droll"]


def test_compact_summary_names_best_models_and_stays_small():
    w = synthetic_windows()
    t = w.target
    preds = {"image": {"vgg16": noisy(t, 0.5, 1), "vit": noisy(t, 0.3, 2)}, "state": {"rf": noisy(t, 0.4, 3)},
             "fusion": {"vgg16+rf": noisy(t, 0.35, 4), "vit+rf": noisy(t, 0.1, 5)}}
    result = evaluate_dataset(w, preds, weights={"vgg16": "random", "vit": "random"}, headline=("vgg16", "rf"),
                              n_boot=200, ci=0.95, seed=0)
    summary = compact_summary(result)
    assert summary["headline"]["pair"] == "vgg16+rf" and summary["best_baseline"]["name"] == "mean"
    assert "best_pair" not in summary and "best_single" not in summary  # picked on test: metrics.json has every model
    assert summary["headline_vs_input"]["vs"] == "state-rf"  # the better of the headline's own two inputs
    assert summary["headline"]["weights"] == "random"  # what `dvc metrics show` prints beside the headline
    assert summary["headline"]["seeds"] == 1 and summary["headline"]["mse_seed_sd"] == 0.0  # one replicate each here
    leaves = [v for group in summary.values() for k, v in group.items() if k != "seeds"]
    assert len(leaves) <= 25 and all(isinstance(v, (str, float)) for v in leaves)


def count_leaves(tree) -> int:
    return sum(count_leaves(v) for v in tree.values()) if isinstance(tree, dict) else 1


def test_the_committed_summary_keeps_dvc_exp_show_within_60_metric_columns():
    """The default's `dvc exp show`: the headline's and the controls' numbers, the rest in metrics.json."""
    import json

    from conftest import ROOT

    summary = json.loads((ROOT / "metrics" / "summary.json").read_text())
    assert count_leaves(summary) <= 60
    for d in (k for k in summary if k != "headline"):
        assert {"headline", "best_baseline", "headline_vs_input", "headline_vs_stack_state"} <= set(summary[d])


def test_every_table_row_of_a_random_weight_model_says_so():
    w = synthetic_windows()
    t = w.target
    preds = {"image": {"efficientnet": noisy(t, 0.3, 1), "vgg16": noisy(t, 0.5, 2)}, "state": {"rf": noisy(t, 0.4, 3)},
             "fusion": {"efficientnet+rf": noisy(t, 0.2, 4), "vgg16+rf": noisy(t, 0.35, 5)}}
    result = evaluate_dataset(w, preds, weights={"efficientnet": "imagenet", "vgg16": "random"},
                              headline=("efficientnet", "rf"), n_boot=100, ci=0.95, seed=0)
    rows = [line for line in tables_markdown({"d": result}, {"d": "bridge"}, {"tables": {}}).splitlines()
            if line.startswith("| ")]
    assert any(r.startswith("| vgg16 (random weights) |") for r in rows)
    assert any(r.startswith("| vgg16+rf (random weights) |") for r in rows)
    assert any(r.startswith("| efficientnet |") for r in rows) and any(r.startswith("| efficientnet+rf |") for r in rows)
    assert not any(r.startswith(("| vgg16 |", "| vgg16+rf |")) for r in rows)
    # a paper model this run did not compare keeps its row, with the paper's numbers only
    paper = {"tables": {}, "bridge": {"image": {"vit": [0.0099, 0.0312, 0.0995], "vgg16": [0.0134, 0.0351, 0.1159]}}}
    rows = [line for line in tables_markdown({"d": result}, {"d": "bridge"}, paper).splitlines() if line.startswith("| ")]
    assert "| vit (paper only: not in this run's compare) | - | - | - | - | - | 0.0099 | 0.0312 | 0.0995 |" in rows
    assert not any(r.startswith("| vgg16 (paper only") for r in rows)  # compared: its own row has the paper's numbers
    assert any(r.startswith("| vgg16 (random weights) |") and r.endswith("| 0.0134 | 0.0351 | 0.1159 |") for r in rows)


def test_scoring_the_test_rows_one_model_at_a_time_gives_the_same_numbers():
    """evaluate reads the test rows only and each model's predictions when it scores it (a
    function per model); the numbers equal those of every row held at once."""
    w = synthetic_windows()
    t = w.target
    preds = {"image": {"vgg16": noisy(t, 0.5, 1), "vgg16_random": noisy(t, 0.9, 6)}, "state": {"rf": noisy(t, 0.4, 3)},
             "fusion": {"vgg16+rf": noisy(t, 0.35, 4), "vgg16_random+rf": noisy(t, 0.5, 5)},
             "strategies": {"vgg16": {"early": noisy(t, 0.45, 8)}}}
    kwargs = {"weights": {"vgg16": "imagenet", "vgg16_random": "random"}, "headline": ("vgg16", "rf"), "n_boot": 200,
              "ci": 0.95, "seed": 0}
    held = evaluate_dataset(w, preds, **kwargs)
    test = w.mask("test")
    only = Windows(**{f: getattr(w, f)[test] for f in ("episode", "step", "split", "fold", "frame_rows", "state",
                                                        "target", "prev_action", "action")}, norm=w.norm)
    loaded = []

    def lazy(name, p):
        return lambda: (loaded.append(name), p[test])[1]

    lazies = {g: {m: lazy(m, p) for m, p in by.items()} for g, by in preds.items() if g != "strategies"}
    lazies["strategies"] = {"vgg16": {"early": lazy("early", preds["strategies"]["vgg16"]["early"])}}
    streamed = evaluate_dataset(only, lazies, **kwargs)
    assert streamed == held
    assert sorted(loaded) == sorted(["vgg16", "vgg16_random", "rf", "vgg16+rf", "vgg16_random+rf", "early"])
    assert held["pretraining"]["vgg16"]["image"]["pretraining_helps"]  # the comparison was really made


def test_the_intervals_resample_training_seeds_as_well_as_test_episodes():
    """A model's scores are means over its replicates; its interval resamples episodes and
    replicates together, so a spread between seeds widens it, and one replicate (or identical
    ones) gives the episode-only bootstrap back."""
    from dmlram.evaluation.metrics import bootstrap_draws, paired, score_errors

    w = synthetic_windows(episodes=40)
    test = w.mask("test")
    t, episodes = w.target[test], w.episode[test]
    std, draws = np.ones(7), bootstrap_draws(len(np.unique(episodes)), 400, seed=0, max_replicates=3)
    one = noisy(t, 0.5, 1)
    single = score_errors(one, t, episodes, std, NAMES, draws, 0.95)
    same = score_errors(np.stack([one] * 3), t, episodes, std, NAMES, draws, 0.95)
    assert same.scores["ci95"] == single.scores["ci95"] and same.scores["mse"] == single.scores["mse"]
    assert same.scores["seeds"]["mse_sd"] == 0.0 and same.scores["seeds"]["replicates"] == 3
    # the episode-only bootstrap, written out: each resample's MSE over its drawn episodes
    err = ((one - t) ** 2).sum(1)
    sums = np.array([err[episodes == e].sum() for e in np.unique(episodes)])
    rows = np.array([(episodes == e).sum() * 7 for e in np.unique(episodes)])
    by_hand = np.quantile(sums[draws.episodes].sum(1) / rows[draws.episodes].sum(1), [0.025, 0.975])
    assert np.allclose(single.scores["ci95"]["mse"], by_hand)

    spread = np.stack([noisy(t, s, k) for k, s in enumerate((0.3, 0.6, 0.9))])
    seeds = score_errors(spread, t, episodes, std, NAMES, draws, 0.95)
    per_seed = seeds.scores["seeds"]["mse"]
    assert np.isclose(seeds.scores["mse"], np.mean(per_seed)) and seeds.scores["seeds"]["mse_sd"] > 0.2
    width = lambda s: np.diff(s.scores["ci95"]["mse"])[0]  # noqa: E731
    fixed = score_errors(np.stack([np.mean(spread, 0)] * 3), t, episodes, std, NAMES, draws, 0.95)
    assert width(seeds) > 3 * width(fixed)  # the seed spread is in the interval
    assert min(per_seed) < seeds.scores["ci95"]["mse"][0] < seeds.scores["mse"] < seeds.scores["ci95"]["mse"][1] < max(per_seed)
    # paired with itself: replicate r against replicate r on the same episodes, exactly 0
    assert paired(seeds, seeds, draws, 0.95)["ci95"] == [0.0, 0.0]
    # a deterministic baseline (one replicate) against the replicates: the seeds' spread remains
    base = score_errors(noisy(t, 0.6, 9), t, episodes, std, NAMES, draws, 0.95)
    diff = paired(seeds, base, draws, 0.95)
    assert diff["ci95"][1] - diff["ci95"][0] > 2 * width(fixed)


def test_the_gripper_is_scored_as_a_decision():
    """Thresholded at 0.5 as the rollouts play it: perfect commands score 1, always-open scores
    the open share in accuracy and 0.5 in balanced accuracy, whatever the share."""
    from dmlram.evaluation.metrics import bootstrap_draws, decision_scores

    rng = np.random.default_rng(0)
    episodes = np.repeat(np.arange(10), 20)
    command = (rng.random(200) < 0.3).astype(float)
    draws = bootstrap_draws(10, 300, 0, max_replicates=2)
    perfect = decision_scores(np.stack([command, command]), command, episodes, draws, 0.95)
    assert perfect["accuracy"] == perfect["balanced_accuracy"] == 1.0
    always_open = decision_scores(np.ones((2, 200)), command, episodes, draws, 0.95)
    assert always_open["accuracy"] == pytest.approx(command.mean()) and always_open["balanced_accuracy"] == 0.5
    lo, hi = always_open["accuracy_ci95"]
    assert lo < command.mean() < hi


def test_the_detectable_difference_shrinks_with_more_test_episodes():
    from dmlram.evaluation.metrics import bootstrap_draws, paired, score_errors

    def detectable(n_episodes: int) -> float:
        rng = np.random.default_rng(1)
        episodes = np.repeat(np.arange(n_episodes), 10)
        target = rng.normal(size=(len(episodes), 2))
        a, b = target + rng.normal(0, 0.5, target.shape), target + rng.normal(0, 0.55, target.shape)
        draws = bootstrap_draws(n_episodes, 400, 0)
        scored = [score_errors(p, target, episodes, np.ones(2), ["x", "y"], draws, 0.95) for p in (a, b)]
        return paired(*scored, draws, 0.95)["detectable_80"]

    assert 0 < detectable(80) < 0.7 * detectable(20)


def test_knn_breaks_exact_ties_by_train_row_on_any_thread_count():
    """Every episode starts from the same state window: many train rows tie exactly. The
    neighbours (and so k chosen on val, and the predictions) must not depend on the threads."""
    from threadpoolctl import threadpool_limits

    from dmlram.evaluation.report import knn_predict

    rng = np.random.default_rng(0)
    x_train = np.repeat(rng.normal(size=(4, 3)), 31, axis=0)  # 4 distinct rows, 31 copies of each
    y_train = rng.normal(size=(len(x_train), 2))
    x = x_train[::31] + 1e-9
    runs = []
    for threads in (1, 2):
        with threadpool_limits(threads):
            runs.append(knn_predict(x_train, y_train, x, [1, 2, 10]))
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a, b)
    # ties go to the earliest train rows: the k first copies of each query's own row
    for k, pred in zip([1, 2, 10], runs[0]):
        np.testing.assert_array_equal(pred, np.stack([y_train[31 * i:31 * i + k].mean(0) for i in range(4)]))
