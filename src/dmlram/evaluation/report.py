"""Everything `evaluate` writes: metrics.json, summary.json and the paper's tables (tables.md)."""

from __future__ import annotations

import json

import numpy as np

from dmlram.core import layout
from dmlram.core.params import LANGUAGE_STRATEGIES, RANDOM_SUFFIX, TEXT_RANDOM_SUFFIX, backbone_architecture
from dmlram.evaluation.metrics import Scored, as_replicates, bootstrap_draws, paired, score_errors

PAPER_TABLES = layout.PAPER_TABLES
BASELINES = ("mean", "previous_action")  # need nothing but the test rows
FITTED_BASELINES = ("per_step_mean", "knn_state")  # fitted on the train rows (kNN's k chosen on val)
KNN_CHOICES = (1, 2, 5, 10, 20, 50)
STACKER = "stack_state"  # the late fusion without its image input (dmlram.models.fusion)
END_TO_END = layout.END_TO_END  # the end-to-end baseline from pixels (dmlram.models.end_to_end), when it ran
PRIVILEGED = layout.PRIVILEGED  # the privileged control (sim only: dmlram.models.privileged)
SPATIAL = layout.SPATIAL  # the spatial variant of the image model (dmlram.models.spatial)
GROUPS = ("image", "state", "fusion", "baseline", END_TO_END, PRIVILEGED, SPATIAL)
# models with a language twin outside the fusion strategies: (with language, without)
LANGUAGE_TWINS = {END_TO_END: (layout.END_TO_END_LANGUAGE, END_TO_END), SPATIAL: (layout.SPATIAL_LANGUAGE, SPATIAL)}


def paper_counterpart(meta: dict) -> str:
    """Which of the paper's two datasets a dataset mirrors, for the side-by-side tables."""
    if meta.get("scene") == "kuka" or meta.get("layout") == "oxe_kuka":
        return "kuka"
    return "bridge"


def baseline_predictions(windows, train=None, val=None) -> dict[str, np.ndarray]:
    """The baselines' standardised predictions of `windows`' rows: the train mean action and the
    previous action; with the train and val windows also the train mean action at each step index
    (the last train step's for later steps) and k nearest neighbours on the state window."""
    out = {
        "mean": np.zeros_like(windows.target),  # the train mean action, on the standardised scale
        "previous_action": windows.prev_action,
    }
    if train is not None and val is not None:
        out["per_step_mean"] = per_step_mean(train, windows)
        out["knn_state"] = knn_state(train, val, windows)
    return out


def per_step_mean(train, windows) -> np.ndarray:
    steps = np.minimum(windows.step, train.step.max())
    fallback = train.target.mean(0)
    means = {t: train.target[train.step == t].mean(0) if (train.step == t).any() else fallback for t in np.unique(steps)}
    return np.stack([means[t] for t in steps]).astype(np.float32)


def knn_state(train, val, windows) -> np.ndarray:
    """k-nearest-neighbour regression on the state model's features (the standardised state window
    and its differences), k the one of KNN_CHOICES with the lowest validation MSE (the smaller k
    on a tie)."""
    from dmlram.data.windows import state_features

    history = windows.norm["state_history"]
    x_train = state_features(train.state, history)
    choices = [k for k in KNN_CHOICES if k <= len(x_train)]
    val_mse = {k: float(((pred - val.target) ** 2).mean())
               for k, pred in zip(choices, knn_predict(x_train, train.target, state_features(val.state, history), choices))}
    best = min(choices, key=lambda k: (val_mse[k], k))
    return knn_predict(x_train, train.target, state_features(windows.state, history), [best])[0].astype(np.float32)


def knn_predict(x_train: np.ndarray, y_train: np.ndarray, x: np.ndarray, ks: list[int]) -> list[np.ndarray]:
    """The mean target of each row's k nearest train rows, for each k of `ks`. Exact ties are
    common (every episode starts from the same state window), so neighbours are ranked by
    distance, then by train row: scipy's cdist (no BLAS, the same sums on any thread count) and a
    stable sort, where a tree or BLAS search picks among tied rows by the thread count."""
    from scipy.spatial.distance import cdist

    block = 2048  # rows of x at a time: a block's distances to every train row stay small
    order = np.concatenate([np.argsort(cdist(x[s:s + block], x_train), axis=1, kind="stable")[:, :max(ks)]
                            for s in range(0, len(x), block)]) if len(x) else np.zeros((0, max(ks)), np.int64)
    return [y_train[order[:, :k]].mean(1) for k in ks]


def evaluate_dataset(windows, preds: dict[str, dict], *, weights: dict, headline: tuple[str, str],
                     n_boot: int, ci: float, seed: int, embedded_with: dict | None = None,
                     replicates: int = 1, train=None, val=None, language_skipped: str | None = None) -> dict:
    """preds: {group: {model: predictions}}, each (R, N, A) (R training replicates, at most
    `replicates`) or (N, A), standardised, for every row of `windows` (which may hold the test
    rows only), or a function returning them: then each model's are loaded when it is scored and
    dropped once reduced (metrics.Scored), so the predictions of one model are held at a time.
    weights / embedded_with: per backbone, the weights used and the precision and hardware its
    frames were embedded with (hardware is an input: bf16 and fp32 differ slightly).

    Returns the full result for metrics.json: every model's scores, and under `headline` the
    headline pair's paired comparisons (the compact summary is `compact_summary` of it)."""
    test = windows.mask("test")
    target, episodes = windows.target[test], windows.episode[test]
    std, mean = np.asarray(windows.norm["action_std"]), np.asarray(windows.norm["action_mean"])
    names = windows.norm["action_names"]
    draws = bootstrap_draws(len(np.unique(episodes)), n_boot, seed, max_replicates=replicates)

    def reduce(pred) -> Scored:
        pred = as_replicates(pred() if callable(pred) else pred)
        return score_errors(pred[:, test], target, episodes, std, names, draws, ci, action_mean=mean)

    preds = {**preds, "baseline": baseline_predictions(windows, train, val)}
    scored = {g: {m: reduce(p) for m, p in preds[g].items()} for g in GROUPS if g in preds}
    if "strategies" in preds:  # {backbone: {strategy: predictions}}, late comes from the fusion group
        scored["strategies"] = {b: {s: reduce(p) for s, p in by.items()} for b, by in preds["strategies"].items()}
    result = {g: {m: s.scores for m, s in scored[g].items()} for g in GROUPS if g in scored}
    result["weights"] = weights
    if embedded_with:
        result["precision"] = embedded_with
    result["test"] = {"episodes": int(len(np.unique(episodes))), "rows": int(test.sum())}
    result["intervals"] = (f"{ci:.0%} two-level bootstrap ({n_boot} resamples): test episodes drawn with replacement "
                           f"and, independently, each model's {replicates} training replicate(s) (seeds); scores are "
                           "means over the replicates; paired differences use the same draws for both models")
    constant = windows.norm.get("constant_action_dims", [])
    result["action_dims"] = {
        "averaged_over": names,
        "constant_on_train": constant,
        "note": (f"{', '.join(constant)} never vary on the train split yet are in every average"
                 if constant else "every action dimension varies on the train split"),
    }

    b, r = headline
    pair = layout.pair(b, r)
    head = scored["fusion"][pair]
    best_base = min(result["baseline"], key=lambda k: result["baseline"][k]["mse"])
    inputs = {layout.image_model(b): scored["image"][b], layout.state_model(r): scored["state"][r]}
    best_input = min(inputs, key=lambda m: inputs[m].scores["mse"])
    result["headline"] = {
        "pair": pair,
        "weights": weights.get(b),
        **({"embedded_with": embedded_with[b]} if embedded_with else {}),
        "vs_best_baseline": {"baseline": best_base, **paired(head, scored["baseline"][best_base], draws, ci)},
        "vs_best_input": {"model": best_input, **paired(head, inputs[best_input], draws, ci)},
    }
    result["pretraining"] = pretraining_ablation(scored, draws, ci, regressor=r)
    if "strategies" in scored:
        result["strategies"], result["strategy_comparison"] = compare_strategies(scored, headline, draws, ci)
        stacker = scored["strategies"].get(b, {}).get(STACKER)
        if stacker is not None:  # the direct test of the paper's claim: is the gain multimodal?
            result["headline"]["vs_stacker"] = {"model": STACKER, **paired(head, stacker, draws, ci)}
    if "strategies" in scored:  # what language buys, and whether the text encoder's pre-training matters
        result["language"] = ({"skipped": language_skipped} if language_skipped else
                              language_ablation(scored["strategies"].get(b, {}), scored["fusion"][pair], draws, ci,
                                                twins={g: scored.get(g, {}) for g in LANGUAGE_TWINS}))
    if SPATIAL in scored:  # does reading where things are (keypoints on mid-level maps) beat the pooled embedding?
        result["headline"]["vs_spatial"] = {"model": SPATIAL, **paired(head, scored[SPATIAL][SPATIAL], draws, ci)}
    if PRIVILEGED in scored:  # what perception costs: the headline against a head told where the object is
        result["headline"]["vs_privileged"] = {"model": PRIVILEGED, **paired(head, scored[PRIVILEGED][PRIVILEGED], draws, ci)}
    if END_TO_END in scored:  # does the frozen-feature late fusion beat a policy trained from pixels?
        result["headline"]["vs_end_to_end"] = {"model": END_TO_END, **paired(head, scored[END_TO_END][END_TO_END], draws, ci)}
        if layout.END_TO_END_LANGUAGE in scored[END_TO_END]:
            result["headline"]["vs_end_to_end_language"] = {
                "model": layout.END_TO_END_LANGUAGE, **paired(head, scored[END_TO_END][layout.END_TO_END_LANGUAGE], draws, ci)}
    return result


def language_ablation(strategies: dict[str, Scored], late: Scored, draws, ci, twins: dict | None = None) -> dict:
    """For each language strategy L fitted (late_language, early_language): its test MSE, L minus
    the same strategy without the instruction (late, early), and L minus L fitted on the text
    encoder's random twin's embeddings (L_random), paired, with two-level intervals; and for the
    other models with a language twin (`twins`: {group: {model: scored}} of LANGUAGE_TWINS' groups,
    the spatial variant and the end-to-end baseline where they ran), the twin minus the model."""
    out = {}
    for group, (with_language, without) in LANGUAGE_TWINS.items():
        scored = (twins or {}).get(group, {})
        if with_language in scored and without in scored:
            out[with_language] = {"mse": float(scored[with_language].mse), "without": without,
                                  "minus_without": paired(scored[with_language], scored[without], draws, ci)}
    for name in LANGUAGE_STRATEGIES:
        if name not in strategies:
            continue
        base_name = name.removesuffix("_language")
        base = late if base_name == "late" else strategies.get(base_name)
        twin = strategies.get(name + TEXT_RANDOM_SUFFIX)
        out[name] = {"mse": float(strategies[name].mse), "without": base_name}
        if base is not None:
            out[name]["minus_without"] = paired(strategies[name], base, draws, ci)
        if twin is not None:
            out[name]["mse_random_encoder"] = float(twin.mse)
            out[name]["random_encoder_minus_without"] = paired(twin, base, draws, ci) if base is not None else None
            out[name]["minus_random_encoder"] = paired(strategies[name], twin, draws, ci)
    return out


def compare_strategies(scored: dict[str, dict[str, Scored]], headline, draws, ci):
    """The headline pair's fusion strategies: late (the paper's, `fusion` group), early (over
    the backbone's features and the state window) and hybrid, scored, and each paired against
    late and against the better of the pair's two single models."""
    b, r = headline
    by_strategy = {"late": scored["fusion"][layout.pair(b, r)], **scored["strategies"].get(b, {})}
    singles = {layout.image_model(b): scored["image"][b], layout.state_model(r): scored["state"][r]}
    best_single = min(singles, key=lambda m: singles[m].scores["mse"])
    comparison = {}
    for s, x in by_strategy.items():
        comparison[s] = {
            "vs_late": paired(x, by_strategy["late"], draws, ci),
            "vs_best_single": {"model": best_single, **paired(x, singles[best_single], draws, ci)},
        }
    return {s: x.scores for s, x in by_strategy.items()}, comparison


def pretraining_ablation(scored: dict[str, dict[str, Scored]], draws, ci, *, regressor: str) -> dict:
    """For each architecture compared both pre-trained (`arch`) and with random weights
    (`arch_random`): the paired test-MSE difference pre-trained minus random (negative = the
    pre-training helps), for the image model alone and fused with the headline regressor."""
    out = {}
    for name in scored["image"]:
        arch, forced_random = backbone_architecture(name)
        random_name = arch + RANDOM_SUFFIX
        if forced_random or random_name not in scored["image"]:
            continue
        rows = {"image": (scored["image"][name], scored["image"][random_name])}
        pretrained, random_twin = layout.pair(name, regressor), layout.pair(random_name, regressor)
        if pretrained in scored["fusion"] and random_twin in scored["fusion"]:
            rows[f"fusion with {regressor}"] = (scored["fusion"][pretrained], scored["fusion"][random_twin])
        out[arch] = {}
        for label, (pre, rnd) in rows.items():
            diff = paired(pre, rnd, draws, ci)
            out[arch][label] = {"mse_pretrained": float(pre.mse), "mse_random": float(rnd.mse),
                                "random_initialisations": rnd.scores["seeds"]["replicates"],
                                "pretrained_minus_random": diff["mse_difference"], "ci95": diff["ci95"],
                                "pretraining_helps": diff["a_better"], "pretraining_hurts": diff["b_better"]}
    return out


def _best(models: dict) -> dict:
    """The model of lowest test MSE: a pick on the rows that score it, so its number is optimistic
    (README and the tables say "picked on test"); the headline is fixed in params beforehand."""
    name = min(models, key=lambda m: models[m]["mse"])
    return {"name": name, "mse": models[name]["mse"]}


def compact_summary(result: dict) -> dict:
    """The numbers per dataset that `dvc metrics diff` / `dvc exp show` compare (<= 31 columns a
    dataset, so that the default's `dvc exp show` stays within 60 metric columns): the headline
    pair's scores, the best baseline, and the headline's paired differences against that
    baseline, its better input and the controls (stack_state, the end-to-end baseline), and what
    the instruction buys (negative = the headline, or the language model, is better), each with
    its interval. Every other model is in metrics.json."""
    h = result["headline"]
    fused = result["fusion"][h["pair"]]

    def diff(d: dict, label: str | None = None) -> dict:
        return {**({"vs": d[label]} if label else {}), "mse_diff": d["mse_difference"], "lo": d["ci95"][0], "hi": d["ci95"][1]}

    decision = {"motion_mse": fused["motion"]["mse"],
                "gripper_balanced_accuracy": fused["gripper"]["balanced_accuracy"]} if "gripper" in fused else {}
    language = result.get("language")
    return {
        "headline": {"pair": h["pair"], "mse": fused["mse"], "mse_lo": fused["ci95"]["mse"][0],
                     "mse_hi": fused["ci95"]["mse"][1], "mae": fused["mae"], "rmse": fused["rmse"],
                     "seeds": fused["seeds"]["replicates"], "mse_seed_sd": fused["seeds"]["mse_sd"],
                     "weights": h["weights"], **decision,
                     **({"embedded_with": h["embedded_with"]} if "embedded_with" in h else {})},
        "best_baseline": _best(result["baseline"]),
        "headline_vs_baseline": diff(h["vs_best_baseline"], "baseline"),
        "headline_vs_input": diff(h["vs_best_input"], "model"),
        **({"headline_vs_stack_state": diff(h["vs_stacker"])} if "vs_stacker" in h else {}),
        **({"headline_vs_end_to_end": diff(h["vs_end_to_end"])} if "vs_end_to_end" in h else {}),
        # the fusion strategies' and the end-to-end baseline's (the spatial twin's is in metrics.json and the tables)
        **({"language_minus_without": {name: diff(r["minus_without"]) for name, r in language.items()
                                       if r.get("minus_without") and not name.startswith(SPATIAL)}}
           if language and "skipped" not in language else {}),
    }


def random_features(model: str, weights: dict) -> bool:
    """Whether a table row's model (a backbone B, or a pair B+R) sees random-weight features."""
    return weights.get(model.split("+", 1)[0]) == "random"


def _fmt(x: float) -> str:
    return f"{x:.4g}"


def tables_markdown(metrics: dict, counterparts: dict[str, str], paper: dict, rollouts: dict | None = None) -> str:
    """tables.md: per dataset the paper's tables with ours beside them, the headline's paired
    differences, the gripper and motion table, the ablations, and (with `rollouts`: each
    dataset's metrics/rollouts/D.json) the closed loop with the power of each comparison."""
    lines = [
        "# DML-RAM tables: ours beside the paper's",
        "",
        "Test-episode MSE / MAE / RMSE. **Ours are on the standardised action scale** (each action",
        "dimension divided by its train-split standard deviation), each the mean over the model's",
        "training replicates (seeds), with 95% two-level bootstrap intervals (test episodes and seeds",
        "resampled together, so they include training noise); raw-unit numbers, every replicate's MSE",
        "and its spread are in metrics/metrics.json. **The paper does not state its",
        "units or action scaling**, so its numbers are shown for orientation, not as a like-for-like",
        "comparison. Baselines (train-mean action, previous action) are in every table. seed SD: the",
        "standard deviation of a model's test MSE over its replicates (deterministic baselines: -).",
        "",
    ]
    numbering = {v: k for k, v in paper["tables"].items()}
    titles = {"image": "image models (Model 1)", "state": "state models (Model 2)", "fusion": "late fusion (Model 3)"}
    for dataset, result in metrics.items():
        twin = counterparts[dataset]
        lines.append(f"## {dataset} (mirrors the paper's {twin} data)")
        lines.append("")
        weights = ", ".join(f"{b}: {w}" for b, w in result["weights"].items())
        seeds = next(iter(result["fusion"].values()))["seeds"]["replicates"]
        lines.append(f"Backbone weights used: {weights}. Test set: {result['test']['episodes']} episodes, "
                     f"{result['test']['rows']} steps. Training replicates (seeds) per model: {seeds}.")
        if result.get("precision"):
            lines.append("Frames embedded with (precision on hardware; another CPU or precision can move the metrics slightly, "
                         "pin image.precision: fp32 to compare across machines): "
                         + ", ".join(f"{b}: {p}" for b, p in result["precision"].items()) + ".")
        lines.append("")
        for group in ("image", "state", "fusion"):
            table_no = numbering.get(f"{twin}.{group}", "?")
            lines.append(f"### Table {table_no}: {twin}, {titles[group]}")
            lines.append("")
            lines.append("| model | MSE | 95% CI | seed SD | MAE | RMSE | paper MSE | paper MAE | paper RMSE |")
            lines.append("|---|---|---|---|---|---|---|---|---|")
            rows = list(result[group].items()) + [(f"baseline: {k}", v) for k, v in result["baseline"].items()]
            for model, m in rows:
                ref = paper.get(twin, {}).get(group, {}).get(model)
                ref_cells = [_fmt(v) for v in ref] if ref else ["-", "-", "-"]
                ci = m["ci95"]["mse"]
                label = f"{model} (random weights)" if random_features(model, result["weights"]) else model
                sd = _fmt(m["seeds"]["mse_sd"]) if m["seeds"]["replicates"] > 1 else "-"
                lines.append(f"| {label} | {_fmt(m['mse'])} | [{_fmt(ci[0])}, {_fmt(ci[1])}] | {sd} | {_fmt(m['mae'])} | "
                             f"{_fmt(m['rmse'])} | " + " | ".join(ref_cells) + " |")
            # the paper's models this run did not compare: their numbers still stand beside ours
            for model, ref in paper.get(twin, {}).get(group, {}).items():
                if model not in result[group]:
                    lines.append(f"| {model} (paper only: not in this run's compare) | - | - | - | - | - | "
                                 + " | ".join(_fmt(v) for v in ref) + " |")
            lines.append("")
        lines += headline_markdown(result)
        lines += end_to_end_markdown(result)
        lines += spatial_markdown(result)
        lines += privileged_markdown(result)
        lines += decision_markdown(result)
        if rollouts is not None:
            lines += closed_loop_markdown(rollouts.get(dataset))
        lines += pretraining_markdown(result.get("pretraining", {}))
        lines += strategies_markdown(result)
        lines += language_markdown(result)
        dims = result.get("action_dims")
        if dims:
            lines += [f"Averages are over all {len(dims['averaged_over'])} action dimensions; {dims['note']}.", ""]
    return "\n".join(lines) + "\n"


def _ci(pair) -> str:
    return f"[{_fmt(pair[0])}, {_fmt(pair[1])}]"


def headline_markdown(result: dict) -> list[str]:
    """The headline's paired comparisons, each with the smallest difference the run could detect."""
    h = result["headline"]
    lines = [f"### The headline ({h['pair']}): paired differences and what this run can detect", "",
             "Paired test-MSE differences (negative: the headline is better) with 95% two-level intervals, and the",
             "smallest true difference this run would detect with 80% power (two-sided, 5%): 2.8 bootstrap standard",
             "errors. A difference smaller than that can be real and still missed; no interval here rules it out.", "",
             "| comparison | difference | 95% CI | detectable at 80% power |", "|---|---|---|---|"]
    for key, label in (("vs_best_baseline", "baseline"), ("vs_best_input", "model"), ("vs_stacker", "model"),
                       ("vs_end_to_end", "model"), ("vs_end_to_end_language", "model")):
        if key not in h:
            continue
        c = h[key]
        lines.append(f"| headline minus {c[label]} | {_fmt(c['mse_difference'])} | {_ci(c['ci95'])} | "
                     f"{_fmt(c['detectable_80'])} |")
    return lines + [""]


def end_to_end_markdown(result: dict) -> list[str]:
    """The end-to-end baseline's row, or the line saying why it is not in this run."""
    lines = ["### The end-to-end baseline (trained from pixels)", ""]
    if END_TO_END not in result:
        return lines + [result.get("end_to_end_not_run", "Not run."), ""]
    lines += ["A CNN over frames t-2..t (end_to_end.image_size px, spatial softmax) and an MLP over the state window,",
              "trained from pixels with the same splits, seeds and early stopping (models/end_to_end.py); no frozen",
              "backbone (end_to_end_language: the same, conditioned on the instruction by FiLM). Test MSE, and the",
              "headline minus it (negative: the frozen-feature late fusion is better).", "",
              "| model | MSE | 95% CI | seed SD | headline minus it | 95% CI | detectable at 80% power |",
              "|---|---|---|---|---|---|---|"]
    for name, m in result[END_TO_END].items():
        c = result["headline"][f"vs_{name}"]
        lines.append(f"| {name} | {_fmt(m['mse'])} | {_ci(m['ci95']['mse'])} | {_fmt(m['seeds']['mse_sd'])} | "
                     f"{_fmt(c['mse_difference'])} | {_ci(c['ci95'])} | {_fmt(c['detectable_80'])} |")
    return lines + [""]


def spatial_markdown(result: dict) -> list[str]:
    """The spatial variant's rows: keypoints on the frozen backbone's mid-level maps."""
    if SPATIAL not in result:
        return []
    lines = ["### The spatial variant (keypoints on the frozen backbone's maps)", "",
             "The frozen backbone's mid-level map of each frame (spatial.backbone; models/spatial.py) through a learned",
             "1x1 convolution and a spatial softmax, with the state features; spatial_language: FiLM from the",
             "instruction on the keypoint maps. Headline minus it: positive means the spatial variant is better.", "",
             "| model | MSE | 95% CI | seed SD | headline minus it | 95% CI |", "|---|---|---|---|---|---|"]
    for name, m in result[SPATIAL].items():
        c = result["headline"]["vs_spatial"] if name == SPATIAL else None
        lines.append(f"| {name} | {_fmt(m['mse'])} | {_ci(m['ci95']['mse'])} | {_fmt(m['seeds']['mse_sd'])} | "
                     + (f"{_fmt(c['mse_difference'])} | {_ci(c['ci95'])} |" if c else "- | - |"))
    return lines + [""]


def privileged_markdown(result: dict) -> list[str]:
    """The privileged control's row: a bound, not a competitor."""
    if PRIVILEGED not in result:
        return []
    m, c = result[PRIVILEGED][PRIVILEGED], result["headline"]["vs_privileged"]
    return ["### The privileged control (sim only: not a competitor)", "",
            "A head on the state features (privileged.regressor for the scene, else the headline's state regressor)",
            "given the true start pose of the named object and the place target, which the scene knows and a camera",
            "must show (models/privileged.py); no frames, no instruction. It bounds what perception and grounding cost",
            "a policy on these demonstrations. Headline minus it: positive means the privileged control is better.", "",
            "| model | MSE | 95% CI | seed SD | headline minus it | 95% CI |", "|---|---|---|---|---|---|",
            f"| privileged (PRIVILEGED) | {_fmt(m['mse'])} | {_ci(m['ci95']['mse'])} | {_fmt(m['seeds']['mse_sd'])} | "
            f"{_fmt(c['mse_difference'])} | {_ci(c['ci95'])} |", ""]


def closed_loop_markdown(rollouts: dict | None) -> list[str]:
    """Success per policy and set of initial conditions, and the headline's McNemar comparisons
    with their power for the effect stated before the run and the conditions 80% power needs."""
    lines = ["### The closed loop", ""]
    if not rollouts or not rollouts.get("sets"):
        return lines + [(rollouts or {}).get("reason", "No closed-loop rollouts for this dataset."), ""]
    lines += ["Successes (95% Wilson interval) from the same initial conditions for every policy, and which object",
              "each rollout lifted; the headline paired with each single model, the headline with language with its",
              "blind control and the privileged control with the headline, by McNemar's exact test. The comparisons",
              "were designed before the run: to detect a policy succeeding in 30 points more conditions than another",
              "that succeeds in 5%, at the 5% level; the table gives this run's power for that effect and the",
              "conditions 80% needs (`rollout.fresh_conditions` raises the fresh ones).", "",
              "| conditions | policy | successes | 95% CI | lifted: named / other / nothing |", "|---|---|---|---|---|"]
    for key in rollouts["sets"]:
        for name, block in rollouts[key].items():
            lo, hi = block["success_ci95"]
            o = block.get("outcomes")
            lifted = f"{o['named']} / {o['other']} / {o['nothing']}" if o else "-"
            lines.append(f"| {key.replace('_', ' ')} | {name} | {block['successes']} of {block['episodes']} | "
                         f"[{lo:.2f}, {hi:.2f}] | {lifted} |")
    lines += ["", "| conditions | comparison | only first / only second | McNemar p | power for the design effect (+0.30) | "
                  "conditions for 80% |", "|---|---|---|---|---|---|"]
    for key in rollouts["sets"]:
        for first, block in rollouts[key].items():
            for other, c in block.get("paired", {}).items():
                d = c.get("design", {})
                lines.append(f"| {key.replace('_', ' ')} | {first} {other.replace('_', ' ')} | {c['only_first']} / "
                             f"{c['only_second']} | {c['mcnemar_exact_p']:.3f} | {d.get('power', float('nan')):.2f} | "
                             f"{d.get('conditions_for_80pct_power') or '> 2000'} |")
    swapped = {name: b["swap"] for name, b in rollouts.get("fresh_swapped", {}).items() if "swap" in b}
    if swapped:
        lines += ["", "The instruction swap: each fresh condition's world again with the other object named. Per",
                  "condition, does the lifted object follow the instruction (the named one both times), or is it the",
                  "same object whichever is named?", "",
                  "| policy | conditions | follows the instruction | same object | neither |", "|---|---|---|---|---|"]
        lines += [f"| {name} | {w['conditions']} | {w['follows_instruction']} | {w['same_object']} | {w['neither']} |"
                  for name, w in swapped.items()]
    return lines + [""]


def decision_markdown(result: dict) -> list[str]:
    """The gripper as a decision (open/close) and the motion dimensions' MSE on their own."""
    rows = [(f"fusion: {m}", v) for m, v in result["fusion"].items()] + \
           [(f"state: {m}", v) for m, v in result["state"].items()] + \
           [(f"image: {m}", v) for m, v in result["image"].items()] + \
           [(f"baseline: {m}", v) for m, v in result["baseline"].items()] + \
           [(f"end to end: {m}", v) for m, v in result.get(END_TO_END, {}).items()]
    rows = [(label, m) for label, m in rows if "gripper" in m]
    if not rows:
        return []
    share = rows[0][1]["gripper"]["open_share"]
    lines = ["### The gripper as a decision, and the motion dimensions alone", "",
             f"Gripper: the raw prediction thresholded at {rows[0][1]['gripper']['threshold']} (open at or above, as the",
             f"rollouts play it) against the recorded command ({share:.0%} of test steps open); balanced accuracy is the",
             "mean of the open and closed recalls (0.5: no better than always one command). Motion: the MSE of the six",
             "motion dimensions without the gripper (standardised). 95% two-level intervals.", "",
             "| model | motion MSE | 95% CI | gripper accuracy | 95% CI | balanced accuracy | 95% CI |",
             "|---|---|---|---|---|---|---|"]
    for label, m in rows:
        g, mo = m["gripper"], m["motion"]
        lines.append(f"| {label} | {_fmt(mo['mse'])} | {_ci(mo['ci95'])} | {g['accuracy']:.3f} | {_ci(g['accuracy_ci95'])} | "
                     f"{g['balanced_accuracy']:.3f} | {_ci(g['balanced_accuracy_ci95'])} |")
    return lines + [""]


def language_markdown(result: dict) -> list[str]:
    """What language buys: each language strategy against itself without the instruction, and
    against the same fitted on the random-weight text encoder's embeddings."""
    lang = result.get("language")
    if lang is None:
        return []
    lines = ["### What language buys", ""]
    if "skipped" in lang:
        return lines + [f"Language models not fitted: {lang['skipped']}.", ""]
    lines += ["Late and early fusion with the instruction's embedding as a third input (the frozen sentence encoder,",
              "and its random-weight twin), paired with the same strategy without it: test MSE differences with 95%",
              "two-level intervals and the smallest difference this run detects at 80% power (negative: language helps).", "",
              "| model | MSE | without language | with minus without | 95% CI | detectable | random encoder MSE | "
              "pre-trained minus random encoder | 95% CI |", "|---|---|---|---|---|---|---|---|---|"]
    for name, r in lang.items():
        w, t = r.get("minus_without"), r.get("minus_random_encoder")
        cells = [_fmt(w["mse_difference"]), _ci(w["ci95"]), _fmt(w["detectable_80"])] if w else ["-", "-", "-"]
        twin = [_fmt(r["mse_random_encoder"]), _fmt(t["mse_difference"]), _ci(t["ci95"])] if t else ["-", "-", "-"]
        lines.append(f"| {name} | {_fmt(r['mse'])} | {r['without']} | " + " | ".join(cells + twin) + " |")
    return lines + [""]


def strategies_markdown(result: dict) -> list[str]:
    if not result.get("strategies"):
        return []
    pair = result["headline"]["pair"]
    lines = [f"### Fusion strategies ({pair})", "",
             "late = the paper's CNN over the two models' predictions; early = one network over the frame embeddings",
             "and the state window; hybrid = the late CNN also seeing low-dimensional projections of both (fusion.py).",
             "Differences are paired test-MSE differences with 95% two-level (episodes x seeds) bootstrap intervals",
             "(negative: better).", "",
             "| strategy | MSE | 95% CI | MAE | RMSE | minus late | 95% CI | minus best single | 95% CI |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s, m in result["strategies"].items():
        c = result["strategy_comparison"][s]
        late, single = c["vs_late"], c["vs_best_single"]
        ci = m["ci95"]["mse"]
        lines.append(f"| {s} | {_fmt(m['mse'])} | [{_fmt(ci[0])}, {_fmt(ci[1])}] | {_fmt(m['mae'])} | {_fmt(m['rmse'])} | "
                     f"{_fmt(late['mse_difference'])} | [{_fmt(late['ci95'][0])}, {_fmt(late['ci95'][1])}] | "
                     f"{_fmt(single['mse_difference'])} ({single['model']}) | "
                     f"[{_fmt(single['ci95'][0])}, {_fmt(single['ci95'][1])}] |")
    return lines + [""]


def pretraining_markdown(ablation: dict) -> list[str]:
    if not ablation:
        return []
    lines = ["### Does pre-training help?", "",
             "The same architecture with ImageNet weights and with seeded random weights, each training replicate",
             "of the random twin its own random initialisation (featurized apart); test MSE, and the paired difference",
             "pre-trained minus random with its 95% two-level bootstrap interval (episodes x replicates: it resamples",
             "the random initialisations with the training seeds; negative: pre-training helps).",
             "", "| architecture | model | MSE pre-trained | MSE random | random inits | difference | 95% CI | verdict |",
             "|---|---|---|---|---|---|---|---|"]
    for arch, rows in ablation.items():
        for label, r in rows.items():
            verdict = ("helps" if r["pretraining_helps"] else "hurts" if r["pretraining_hurts"]
                       else "no clear difference")
            lines.append(f"| {arch} | {label} | {_fmt(r['mse_pretrained'])} | {_fmt(r['mse_random'])} | {r['random_initialisations']} | "
                         f"{_fmt(r['pretrained_minus_random'])} | [{_fmt(r['ci95'][0])}, {_fmt(r['ci95'][1])}] | {verdict} |")
    return lines + [""]


def load_paper_tables() -> dict:
    return json.loads(PAPER_TABLES.read_text())
