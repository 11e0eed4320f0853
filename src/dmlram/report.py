"""Everything `evaluate` writes: metrics.json, summary.json and the paper's tables (tables.md)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .metrics import bootstrap_draws, paired_difference, score

PAPER_TABLES = Path("reference/paper_tables.json")
BASELINES = ("mean", "previous_action")
GROUPS = ("image", "state", "fusion", "baseline")


def paper_counterpart(meta: dict) -> str:
    """Which of the paper's two datasets a dataset mirrors, for the side-by-side tables."""
    if meta.get("scene") == "kuka" or meta.get("layout") == "oxe_kuka":
        return "kuka"
    return "bridge"


def baseline_predictions(windows) -> dict[str, np.ndarray]:
    return {
        "mean": np.zeros_like(windows.target),  # the train mean action, on the standardised scale
        "previous_action": windows.prev_action,
    }


def evaluate_dataset(windows, preds: dict[str, dict[str, np.ndarray]], weights: dict, headline: tuple[str, str],
                     n_boot: int, ci: float, seed: int) -> tuple[dict, dict]:
    """preds: {group: {model: (N, A) standardised predictions for every window row}}."""
    test = windows.mask("test")
    target, episodes = windows.target[test], windows.episode[test]
    std = np.asarray(windows.norm["action_std"])
    names = windows.norm["action_names"]
    draws = bootstrap_draws(len(np.unique(episodes)), n_boot, seed)
    preds = {**preds, "baseline": baseline_predictions(windows)}
    result = {g: {m: score(p[test], target, episodes, std, names, draws, ci) for m, p in preds[g].items()}
              for g in GROUPS if g in preds}
    result["weights"] = weights
    result["test"] = {"episodes": int(len(np.unique(episodes))), "rows": int(test.sum())}

    b, r = headline
    pair = f"{b}+{r}"
    head_pred = preds["fusion"][pair][test]
    best_base = min(BASELINES, key=lambda k: result["baseline"][k]["mse"])
    singles = {f"image-{b}": preds["image"][b], f"state-{r}": preds["state"][r]}
    single_mse = {f"image-{b}": result["image"][b]["mse"], f"state-{r}": result["state"][r]["mse"]}
    best_single = min(single_mse, key=single_mse.get)
    summary = {
        "pair": pair,
        **{k: result["fusion"][pair][k] for k in ("mse", "mae", "rmse", "ci95")},
        "raw": result["fusion"][pair]["raw"],
        "weights": weights.get(b),
        "vs_best_baseline": {"baseline": best_base, **paired_difference(
            head_pred, preds["baseline"][best_base][test], target, episodes, draws, ci)},
        "vs_best_single_model": {"model": best_single, **paired_difference(
            head_pred, singles[best_single][test], target, episodes, draws, ci)},
    }
    return result, summary


def _fmt(x: float) -> str:
    return f"{x:.4g}"


def tables_markdown(metrics: dict, counterparts: dict[str, str], paper: dict) -> str:
    lines = [
        "# DML-RAM tables: ours beside the paper's",
        "",
        "Test-episode MSE / MAE / RMSE. **Ours are on the standardised action scale** (each action",
        "dimension divided by its train-split standard deviation) with 95% bootstrap intervals over",
        "test episodes; raw-unit numbers are in metrics/metrics.json. **The paper does not state its",
        "units or action scaling**, so its numbers are shown for orientation, not as a like-for-like",
        "comparison. Baselines (train-mean action, previous action) are in every table.",
        "",
    ]
    numbering = {v: k for k, v in paper["tables"].items()}
    titles = {"image": "image models (Model 1)", "state": "state models (Model 2)", "fusion": "late fusion (Model 3)"}
    for dataset, result in metrics.items():
        twin = counterparts[dataset]
        lines.append(f"## {dataset} (mirrors the paper's {twin} data)")
        lines.append("")
        weights = ", ".join(f"{b}: {w}" for b, w in result["weights"].items())
        lines.append(f"Backbone weights used: {weights}. Test set: {result['test']['episodes']} episodes, "
                     f"{result['test']['rows']} steps.")
        lines.append("")
        for group in ("image", "state", "fusion"):
            table_no = numbering.get(f"{twin}.{group}", "?")
            lines.append(f"### Table {table_no}: {twin}, {titles[group]}")
            lines.append("")
            lines.append("| model | MSE | 95% CI | MAE | RMSE | paper MSE | paper MAE | paper RMSE |")
            lines.append("|---|---|---|---|---|---|---|---|")
            rows = list(result[group].items()) + [(f"baseline: {k}", v) for k, v in result["baseline"].items()]
            for model, m in rows:
                ref = paper.get(twin, {}).get(group, {}).get(model)
                ref_cells = [_fmt(v) for v in ref] if ref else ["-", "-", "-"]
                ci = m["ci95"]["mse"]
                lines.append(f"| {model} | {_fmt(m['mse'])} | [{_fmt(ci[0])}, {_fmt(ci[1])}] | {_fmt(m['mae'])} | "
                             f"{_fmt(m['rmse'])} | " + " | ".join(ref_cells) + " |")
            lines.append("")
    return "\n".join(lines) + "\n"


def load_paper_tables() -> dict:
    return json.loads(PAPER_TABLES.read_text())
