"""evaluate's numbers on synthetic predictions: the pretraining ablation, the compact summary,
constant action dimensions."""

import numpy as np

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
    assert summary["headline"]["pair"] == "vgg16+rf" and summary["best_pair"]["name"] == "vit+rf"
    assert summary["best_single"]["name"] == "image-vit" and summary["best_baseline"]["name"] == "mean"
    assert summary["headline_vs_input"]["vs"] == "state-rf"  # the better of the headline's own two inputs
    assert summary["headline"]["weights"] == "random"  # what `dvc metrics show` prints beside the headline
    leaves = [v for group in summary.values() for v in group.values()]
    assert len(leaves) <= 25 and all(isinstance(v, (str, float)) for v in leaves)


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
