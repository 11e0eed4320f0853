"""The rollout figure: success per policy with Wilson intervals and a filmstrip of one rollout."""

from __future__ import annotations

import numpy as np

from dmlram.analysis.rollout.policies import POLICIES
from dmlram.core.figures import pyplot, save_figure

FILM_FRAMES = 6


SET_LABELS = {"test_episodes": "test episodes", "fresh_conditions": "fresh conditions"}


def plot_rollouts(dataset: str, summary: dict, film: dict | None, out_png, frames: int = FILM_FRAMES) -> None:
    """Success rate per policy with its 95% Wilson interval, one bar per set of initial
    conditions (test episodes, fresh conditions), and a filmstrip of `frames` evenly spaced frames
    of one rollout (the headline's, when run)."""
    plt = pyplot()
    sets = [k for k in SET_LABELS if k in summary]
    first = summary[sets[0]]
    names = [n for n in POLICIES if n in first] + [n for n in first if n not in POLICIES]
    has_film = bool(film and film["frames"])
    fig = plt.figure(figsize=(1.7 * frames, 5.6 if has_film else 3.4))
    grid = fig.add_gridspec(2 if has_film else 1, frames, height_ratios=[1.6, 1] if has_film else [1], hspace=0.35)
    ax = fig.add_subplot(grid[0, :])
    width = 0.8 / len(sets)
    for k, key in enumerate(sets):
        block = summary[key]
        rate = np.array([block[n]["success_rate"] for n in names], float)
        lo = np.array([block[n]["success_ci95"][0] for n in names], float)
        hi = np.array([block[n]["success_ci95"][1] for n in names], float)
        colours = ["tab:gray" if n == "scripted" else "tab:red" if n == "headline" else "tab:blue" for n in names]
        x = np.arange(len(names)) + (k - (len(sets) - 1) / 2) * width
        ax.bar(x, rate, width=width * 0.95, color=colours, alpha=0.85 if k == 0 else 0.45,
               hatch=None if k == 0 else "//", edgecolor="black", lw=0.3,
               label=f"{SET_LABELS[key]} ({block[names[0]]['episodes']})")
        ax.errorbar(x, rate, yerr=[rate - lo, hi - rate], fmt="none", ecolor="black", capsize=3, lw=1)
        for xi, n in zip(x, names):
            s = block[n]
            label = f"{s['successes']}/{s['episodes']}"
            if s.get("final_distance_m"):
                label += f"\n{100 * s['final_distance_m']['mean']:.1f}cm"
            ax.text(xi, 1.04, label, ha="center", va="bottom", fontsize=6)
    ax.set_xticks(np.arange(len(names)), [n.replace("_", " ") for n in names], fontsize=8)
    ax.set_ylim(0, 1.3)
    ax.set_yticks([0, 0.25, 0.5, 0.75, 1.0])
    ax.set_ylabel("success rate (95% Wilson)")
    ax.legend(fontsize=7, loc="center right")
    steps = first[names[0]].get("max_steps", "?")
    ax.set_title(f"{dataset}: closed-loop success (lift > 5 cm within {steps} steps; labels: successes, "
                 "mean final distance to target)", fontsize=8)
    if has_film:
        shots = film["frames"]
        idx = np.linspace(0, len(shots) - 1, min(frames, len(shots))).round().astype(int)
        shots_axes = []
        for c in range(frames):
            a = fig.add_subplot(grid[1, c])
            shots_axes.append(a)
            a.axis("off")
            if c < len(idx):
                a.imshow(shots[idx[c]])
                a.set_title(f"t={idx[c]}", fontsize=7)
        outcome = "success" if film["success"] else "failure"
        if film["steps_to_success"]:
            outcome += f", lifted at step {film['steps_to_success']}"
        first, last = shots_axes[0].get_position(), shots_axes[-1].get_position()
        said = f"\ninstruction: \"{film['instruction']}\"" if film.get("instruction") else ""
        fig.text((first.x0 + last.x1) / 2, first.y0 - 0.02, f"{film['policy']} policy from the initial conditions "
                 f"of {film['source_id']}: {outcome}, final distance to target {100 * film['final_distance_m']:.1f} cm"
                 + said, ha="center", va="top", fontsize=8)
    save_figure(fig, out_png)
