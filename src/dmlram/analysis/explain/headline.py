"""Everything the explain stage computes and writes for one exported headline: its inputs and
outputs are paths (the stage takes them from `dmlram.core.layout`), its timings are returned."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import torch

from dmlram.analysis.explain.figures import plot_modalities, plot_saliency, plot_state_importance
from dmlram.analysis.explain.importance import REPEATS, state_importance
from dmlram.analysis.explain.occlusion import modality_occlusion, occluded_predictions, occlusion_means
from dmlram.analysis.explain.rounding import sig6, sig6_list
from dmlram.analysis.explain.saliency import IG_STEPS, SALIENCY_FRAMES, choose_frames, read_frames, saliency_maps
from dmlram.core import layout
from dmlram.core.atomic import write_json
from dmlram.core.errors import ContractError
from dmlram.data.preds import read_preds
from dmlram.data.windows import read_window_index, read_windows
from dmlram.deploy.policy import HeadlinePolicy

log = logging.getLogger(__name__)


def explain_headline(dataset: str, *, backbone: str, regressor: str, seed: int, headline_dir, windows_dir, raw_dir,
                     preds: dict[str, Path], out_json, out_plots: dict[str, Path], n_repeats: int = REPEATS,
                     n_frames: int = SALIENCY_FRAMES, n_steps: int = IG_STEPS, baseline: str = "blur") -> tuple[dict, dict]:
    """Explain the headline exported in `headline_dir` on the test rows of `windows_dir` (frames
    from `raw_dir`; `preds`: the out-of-fold predictions' files of the pair's "image", "state" and
    "fusion" models); writes `out_json` and the three
    figures of `out_plots` ({"modalities", "state", "saliency"}: path). Returns (the JSON
    written, seconds per part)."""
    torch.manual_seed(seed)
    d = dataset
    policy = HeadlinePolicy.from_pretrained(headline_dir)
    m = policy.manifest
    if (m["backbone"], m["regressor"]) != (backbone, regressor):
        raise ContractError(f"{headline_dir}: holds {m['backbone']}+{m['regressor']}, params say "
                            f"{backbone}+{regressor}; run `dvc repro` (export writes it)")
    # the windows of the test rows only; the image and state predictions of every row are read
    # once, for the occlusion means over the train rows, then cut to the test rows
    index = read_window_index(windows_dir)
    test_rows = np.flatnonzero(index.mask("test"))  # their global row numbers
    windows = read_windows(windows_dir, split="test")
    # replicate 0 of each: the models the exported headline holds
    image_pred, state_pred = (read_preds(preds[kind], index, replicate=0)[0] for kind in ("image", "state"))
    means = occlusion_means(image_pred, state_pred, index.mask("train"))
    image_pred, state_pred = image_pred[test_rows], state_pred[test_rows]
    fusion_pred = read_preds(preds["fusion"], windows, split="test", replicate=0)[0]
    names = windows.norm["action_names"]
    pair = layout.pair(backbone, regressor)
    clock = time.perf_counter()

    modalities = modality_occlusion(policy.fusion, means, image_pred, state_pred, windows.target, names)
    intact = occluded_predictions(policy.fusion, image_pred, state_pred, means)["intact"]
    modalities["max_abs_diff_vs_fusion_preds"] = sig6(np.abs(intact - fusion_pred).max())
    t_mod = time.perf_counter()

    state = state_importance(policy.state_model, policy.fusion, windows, image_pred, n_repeats=n_repeats, seed=seed)
    t_state = time.perf_counter()

    rows = choose_frames(windows, n_frames, seed)
    frames = read_frames(raw_dir, windows.frame_rows[rows])
    features = m["features"]
    maps, per_frame = saliency_maps(policy.embedder, policy.head, frames, baseline=baseline, n_steps=n_steps)
    if maps.shape != frames.shape[:1] + frames.shape[2:4] or not np.isfinite(maps).all():
        raise ContractError(f"{d}: saliency maps of shape {maps.shape} are not finite frame-sized maps")  # a bug guard
    for r, info in zip(rows, per_frame):
        info.update({"row": int(test_rows[r]), "episode": int(windows.episode[r]), "step": int(windows.step[r]),
                     "frame_rows": windows.frame_rows[r].tolist(), "target": sig6_list(windows.target[r])})
    t_sal = time.perf_counter()

    result = {
        "dataset": d, "headline": pair, "backbone": backbone, "regressor": regressor, "seed": seed,
        "units": "standardised action units (train statistics), test episodes",
        "test": {"episodes": int(len(np.unique(windows.episode))), "rows": len(windows)},
        "action_names": names,
        "modalities": modalities,
        "state_importance": state,
        "saliency": {
            "method": "integrated gradients (captum), frame t's pixels, frames t-2 and t-1 fixed, fp32",
            "target": "the prediction's component along its own direction", "baseline": baseline,
            "n_steps": n_steps, "map": "attribution summed over colour channels, frame-sized",
            "features": {k: features.get(k) for k in ("backbone", "weights_used", "input_size", "resize")},
            "frames": per_frame,
        },
    }
    write_json(out_json, result)
    plots = out_plots
    plot_modalities(modalities, f"{d}: headline {pair}, test MSE with an input replaced by its train mean",
                    plots["modalities"])
    plot_state_importance(state, f"{d}: {regressor} state model, permutation importance of state groups (test)",
                          plots["state"])
    labels = [f"ep {f['episode']} t={f['step']}" for f in per_frame]
    plot_saliency(frames, maps, labels, f"{d}: {backbone} image model, integrated gradients ({baseline} baseline)",
                  plots["saliency"])
    seconds = {"modalities_s": round(t_mod - clock, 3), "state_s": round(t_state - t_mod, 3),
               "saliency_s": round(t_sal - t_state, 3), "plots_s": round(time.perf_counter() - t_sal, 3)}
    log.info("%s/%s: MSE intact %.4g, image occluded %.4g, state occluded %.4g; top state group %s",
             d, pair, modalities["mse"]["intact"]["mean"], modalities["mse"]["image_occluded"]["mean"],
             modalities["mse"]["state_occluded"]["mean"], state["ranking"][0])
    return result, seconds
