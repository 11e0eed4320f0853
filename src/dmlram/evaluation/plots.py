"""The paper's Figures 2-4 (bar charts per model) and the predicted-vs-actual plot."""

from __future__ import annotations

import numpy as np

from dmlram.core.figures import pyplot, save_figure


def embedded_with_line(labels: dict[str, str]) -> str:
    """One line naming what each backbone was embedded with (one label when all agree)."""
    unique = sorted(set(labels.values()))
    if len(unique) == 1:
        return f"embedded in {unique[0]}"
    return "embedded in " + "; ".join(f"{b}: {label}" for b, label in labels.items())


METRICS = ("mse", "mae", "rmse")
TITLES = {"image": "Figure 2: image models", "state": "Figure 3: state models", "fusion": "Figure 4: late-fusion pairs",
          "strategies": "Fusion strategies of the headline pair"}  # one per layout.FIGURES


def metric_bars(result: dict, group: str, dataset: str, out_png, headline: str | None = None) -> None:
    """MSE, MAE, RMSE per model of `group` with 95% intervals; the baselines as dashed lines."""
    plt = pyplot()
    models = list(result[group])
    fig, axes = plt.subplots(1, 3, figsize=(4.2 * 3, 3.8))
    colours = plt.get_cmap("tab10")
    for ax, metric in zip(axes, METRICS):
        values = np.array([result[group][m][metric] for m in models])
        ci = np.array([result[group][m]["ci95"][metric] for m in models])
        yerr = np.abs(np.vstack([values - ci[:, 0], ci[:, 1] - values]))
        bars = ax.bar(range(len(models)), values, yerr=yerr, capsize=3,
                      color=[colours(i % 10) for i in range(len(models))])
        weights = result.get("weights", {})
        for bar, model in zip(bars, models):
            if weights.get(model.split("+", 1)[0]) == "random":  # random-weight features (an ablation twin, or no ImageNet file)
                bar.set_hatch("//")
        if headline in models:
            bars[models.index(headline)].set_edgecolor("black")
            bars[models.index(headline)].set_linewidth(2)
        for style, (name, base) in zip(("--", ":", "-.", (0, (1, 3))), result["baseline"].items()):
            ax.axhline(base[metric], color="dimgray", linestyle=style, linewidth=1.2,
                       label=f"baseline: {name.replace('_', ' ')}")
        ax.set_xticks(range(len(models)))
        ax.set_xticklabels(models, rotation=30 if len(models) > 3 else 0, ha="right" if len(models) > 3 else "center", fontsize=8)
        ax.set_title(metric.upper())
        ax.set_ylabel(f"{metric.upper()} (standardised action units)", fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper left")
    weights = ", ".join(f"{b}: {w}" for b, w in result.get("weights", {}).items())
    title = f"{TITLES[group]} on {dataset} (test episodes, 95% bootstrap CI)"
    if weights and group in ("image", "fusion"):
        title += f"\nbackbone weights: {weights}; hatched = random-weight features"
    if result.get("precision") and group != "state":
        title += f"\n{embedded_with_line(result['precision'])}"
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, out_png)


def pred_vs_actual(actual: np.ndarray, predicted: np.ndarray, names: list[str], title: str, out_png) -> None:
    cols = min(4, len(names))
    plt = pyplot()
    rows = int(np.ceil(len(names) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.0 * cols, 2.8 * rows), squeeze=False)
    for i, name in enumerate(names):
        ax = axes[i // cols][i % cols]
        ax.scatter(actual[:, i], predicted[:, i], s=4, alpha=0.5)
        lo, hi = float(min(actual[:, i].min(), predicted[:, i].min())), float(max(actual[:, i].max(), predicted[:, i].max()))
        ax.plot([lo, hi], [lo, hi], color="gray", linewidth=1)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("actual (raw units)", fontsize=7)
        ax.set_ylabel("predicted", fontsize=7)
        ax.tick_params(labelsize=6)
    for j in range(len(names), rows * cols):
        axes[j // cols][j % cols].axis("off")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, out_png)


def language_differences(language: dict | None, dataset: str, out_png) -> None:
    """What language buys, as a forest plot: for each language strategy, the paired test-MSE
    difference with minus without the instruction (pre-trained encoder, and its random twin), and
    pre-trained minus random encoder, each with its 95% two-level interval; or a line saying why
    there are no language models for this dataset."""
    plt = pyplot()
    if not language or "skipped" in language:
        fig, ax = plt.subplots(figsize=(7, 1.4))
        ax.axis("off")
        reason = (language or {}).get("skipped", "no language strategy in fusion.compare")
        ax.text(0.5, 0.5, f"{dataset}: no language models\n{reason}", ha="center", va="center", fontsize=9, wrap=True)
        save_figure(fig, out_png)
        return
    rows = []
    for name, r in language.items():
        base = r["without"]
        for label, key in ((f"{name} minus {base}", "minus_without"),
                           (f"{name}_random minus {base}", "random_encoder_minus_without"),
                           (f"{name} minus {name}_random", "minus_random_encoder")):
            if r.get(key):
                rows.append((label, r[key]["mse_difference"], r[key]["ci95"]))
    fig, ax = plt.subplots(figsize=(7.5, 0.5 * len(rows) + 1.4))
    y = np.arange(len(rows))[::-1]
    diffs = np.array([d for _, d, _ in rows])
    lo = np.array([c[0] for _, _, c in rows])
    hi = np.array([c[1] for _, _, c in rows])
    colours = ["tab:green" if top < 0 else "tab:red" if bottom > 0 else "tab:gray" for bottom, top in zip(lo, hi)]
    for yi, d, bottom, top, c in zip(y, diffs, lo, hi, colours):
        ax.errorbar([d], [yi], xerr=[[d - bottom], [top - d]], fmt="o", color=c, ecolor=c, capsize=4, lw=1.5)
    ax.axvline(0, color="black", lw=0.8)
    ax.set_yticks(y, [label for label, _, _ in rows], fontsize=8)
    ax.set_xlabel("paired test-MSE difference (standardised; negative: the first is better)", fontsize=8)
    ax.set_title(f"{dataset}: what language buys (95% two-level bootstrap intervals)", fontsize=9)
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    save_figure(fig, out_png)
