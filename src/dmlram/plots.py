"""Figures: the episodes contact sheet and the paper's Figures 2-4 (bar charts per model)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no screen here or in CI
import matplotlib.pyplot as plt
import numpy as np
import pyarrow.parquet as pq

from .atomic import atomic_path
from .contract import decode_image


def _save(fig, path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)


def contact_sheet(steps_path, meta: dict, out_png, episodes: int = 4, frames: int = 6) -> None:
    """A grid: one row per episode (the first few), `frames` evenly spaced steps across it."""
    table = pq.read_table(steps_path, columns=["episode", "step"])
    ep, step = table["episode"].to_numpy(), table["step"].to_numpy()
    chosen = np.unique(ep)[:episodes]
    info = {e["episode"]: e for e in meta.get("episode_info", [])}
    rows = []
    for e in chosen:
        idx = np.flatnonzero(ep == e)
        rows.append(idx[np.linspace(0, len(idx) - 1, min(frames, len(idx))).round().astype(int)])
    wanted = sorted({int(i) for r in rows for i in r})
    images = dict(zip(wanted, pq.read_table(steps_path, columns=["image"]).take(wanted)["image"].to_pylist()))
    fig, axes = plt.subplots(len(rows), frames, figsize=(1.6 * frames, 1.7 * len(rows)), squeeze=False)
    for r, (e, idx) in enumerate(zip(chosen, rows)):
        for c in range(frames):
            ax = axes[r][c]
            ax.axis("off")
            if c < len(idx):
                ax.imshow(decode_image(images[int(idx[c])]))
                ax.set_title(f"t={step[idx[c]]}", fontsize=7)
        label = f"ep {e}"
        if "success" in info.get(int(e), {}):
            label += " ok" if info[int(e)]["success"] else " failed"
        axes[r][0].text(-0.1, 0.5, label, transform=axes[r][0].transAxes, ha="right", va="center", fontsize=8)
    fig.suptitle(f"{meta['dataset']}: first {len(rows)} episodes ({meta['source']})", fontsize=9)
    _save(fig, out_png)
