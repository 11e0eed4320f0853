"""The episodes contact sheet fetch draws beside the raw data (plots/<dataset>/episodes.png)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dmlram.core.figures import pyplot, save_figure
from dmlram.data.contract import decode_image, part_paths, take_images


def contact_sheet(raw_dir, meta: dict, out_png, episodes: int = 4, frames: int = 6) -> None:
    """A grid: one row per episode (the first few), `frames` evenly spaced steps across it."""
    plt = pyplot()
    table = pa.concat_tables(pq.read_table(p, columns=["episode", "step"]) for p in part_paths(raw_dir, meta))
    ep, step = table["episode"].to_numpy(), table["step"].to_numpy()
    chosen = np.unique(ep)[:episodes]
    info = {e["episode"]: e for e in meta.get("episode_info", [])}
    rows = []
    for e in chosen:
        idx = np.flatnonzero(ep == e)
        rows.append(idx[np.linspace(0, len(idx) - 1, min(frames, len(idx))).round().astype(int)])
    wanted = sorted({int(i) for r in rows for i in r})
    images = take_images(raw_dir, wanted)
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
    save_figure(fig, out_png)
