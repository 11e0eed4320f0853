"""The explain stage's three figures: occluded-input MSE, state-group importance, saliency maps."""

from __future__ import annotations

import numpy as np

from dmlram.analysis.explain.occlusion import OCCLUSIONS
from dmlram.core.figures import pyplot, save_figure


def plot_modalities(result: dict, title: str, out_png) -> None:
    plt = pyplot()
    mse = result["mse"]
    dims = list(mse["intact"]["per_dimension"])
    labels = dims + ["mean"]
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(labels) + 2), 3.8))
    width = 0.8 / len(OCCLUSIONS)
    names = {"intact": "intact", "image_occluded": "image input occluded", "state_occluded": "state input occluded",
             "both_occluded": "both occluded (mean inputs)"}
    for i, k in enumerate(OCCLUSIONS):
        values = [mse[k]["per_dimension"][d] for d in dims] + [mse[k]["mean"]]
        ax.bar(np.arange(len(labels)) + (i - (len(OCCLUSIONS) - 1) / 2) * width, values, width, label=names[k])
    ax.axvline(len(dims) - 0.5, color="gray", linewidth=0.8)
    ax.set_xticks(range(len(labels)))
    ax.set_xticklabels(labels, fontsize=8)
    ax.set_ylabel("test MSE (standardised units)", fontsize=8)
    ax.set_title(title, fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7)
    save_figure(fig, out_png)


def plot_state_importance(result: dict, title: str, out_png) -> None:
    plt = pyplot()
    groups = result["ranking"][::-1]  # the most important on top
    g = result["groups"]
    y = np.arange(len(groups))
    fig, ax = plt.subplots(figsize=(7.0, 1.0 + 0.45 * len(groups)))
    ax.barh(y + 0.2, [g[k]["mse_increase_mean"] for k in groups], 0.4, xerr=[g[k]["mse_increase_std"] for k in groups],
            capsize=3, label=f"state model (MSE {result['baseline_mse']:.3g})")
    ax.barh(y - 0.2, [g[k]["headline_mse_increase_mean"] for k in groups], 0.4,
            xerr=[g[k]["headline_mse_increase_std"] for k in groups], capsize=3,
            label=f"headline fusion (MSE {result['headline_baseline_mse']:.3g})")
    ax.set_yticks(y)
    ax.set_yticklabels([f"{k} ({len(g[k]['states'])})" for k in groups], fontsize=8)
    ax.axvline(0, color="black", linewidth=0.8)
    ax.set_xlabel(f"test MSE increase when the group is permuted (mean ± std of {result['n_repeats']})", fontsize=8)
    ax.set_title(title, fontsize=9)
    ax.grid(axis="x", alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    save_figure(fig, out_png)


def plot_saliency(frames: np.ndarray, maps: np.ndarray, labels: list[str], title: str, out_png) -> None:
    """One row per window: frames t-2, t-1, t and |attribution| over frame t (99th percentile = 1)."""
    plt = pyplot()
    k, n_frames = frames.shape[:2]
    cols = n_frames + 1
    fig, axes = plt.subplots(k, cols, figsize=(2.1 * cols, 2.2 * k), squeeze=False)
    for r in range(k):
        for c in range(n_frames):
            axes[r][c].imshow(frames[r, c])
            if r == 0:
                axes[r][c].set_title(f"frame t-{n_frames - 1 - c}" if c < n_frames - 1 else "frame t", fontsize=8)
        heat = np.abs(maps[r])
        scale = np.percentile(heat, 99) or heat.max() or 1.0
        axes[r][-1].imshow(frames[r, -1], alpha=0.45)
        im = axes[r][-1].imshow(np.clip(heat / scale, 0, 1), cmap="inferno", alpha=0.7, vmin=0, vmax=1)
        if r == 0:
            axes[r][-1].set_title("|IG| over frame t", fontsize=8)
        axes[r][0].text(-0.08, 0.5, labels[r], transform=axes[r][0].transAxes, ha="right", va="center", fontsize=7)
        for ax in axes[r]:
            ax.set_xticks([])
            ax.set_yticks([])
    fig.colorbar(im, ax=axes[:, -1].tolist(), shrink=0.6, label="relative attribution")
    fig.suptitle(title, fontsize=9)
    save_figure(fig, out_png)
