"""Explanations of the headline pair (the `explain@D` stage): what its prediction relies on.

Three views, all on the test episodes, in standardised action units (train statistics):

1. Modalities (`modality_occlusion`). The headline fusion CNN's test MSE per action dimension
   with its image input, its state input, or both replaced by their *training mean* (occlusion):
   the mean over the train rows of that channel's out-of-fold predictions, i.e. the average of
   the very inputs the CNN was fitted on. With both replaced every row gets the prediction for the
   mean inputs, so that column is a constant predictor; the gap between "image occluded" and
   "intact" is what the image model adds given the state model, and vice versa.

2. State groups (`group_permutation_importance`). Permutation importance of the headline state
   model over named groups of state dimensions (`state_groups`: joint positions, velocities,
   efforts, end-effector pose, gripper; unrecognised names become one group each). A group's
   columns are permuted *together*: every lag of its dimensions in the state window and their
   step-to-step differences (`group_columns`, the layout of `windows.state_features`), with
   one row permutation shared by all of them. `sklearn.inspection.permutation_importance`
   permutes one column at a time and has no notion of groups, so its protocol is reproduced here
   by hand: a `RandomState(seed)` draws one seed, each group starts from that seed and reshuffles
   the same index vector `n_repeats` times, the score is the (uniformly averaged) MSE and the
   importance is the increase over the intact MSE, reported as mean and std over repeats. With
   one-column groups the numbers equal scikit-learn's exactly (a test checks it). The same
   permuted rows are also passed through the fusion CNN (image input intact), which says how much
   the headline as a whole relies on each group.

3. Image saliency (`saliency_maps`). Integrated gradients (Captum) of the headline image model,
   i.e. the frozen backbone followed by the trained `ImageHead`, with respect to the pixels of
   frame t (frames t-2 and t-1 held fixed at their embeddings), in fp32, from a blurred (or
   black) copy of the frame as baseline. Preprocessing is the embedder's own, re-done on a float
   tensor so that gradients flow (resize, centre crop, normalise: `preprocess_float`; it differs
   from the uint8 path used at featurize time by that path's rounding, and from the features by
   their precision where featurize ran in bf16: the output records how far the float path's
   prediction is from the embedder's own, `max_abs_diff_vs_embedder_path`). The frames drawn
   (`choose_frames`) come from distinct test episodes, seeded. The attributed scalar is, by
   default, the prediction's component along its own direction (`<f(x), f(frame)>/|f(frame)|`):
   which pixels push the predicted action away from what the baseline frame gives, in the
   direction predicted; an integer `target` attributes one action dimension instead. A map is
   the attribution summed over colour channels, with the frame's height and width.

Outputs: `metrics/explain/<D>.json` (`metrics_path`) and `plots/<D>/explain_*.png` (`plot_paths`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from . import layout, timing
from .atomic import write_json
from .errors import ContractError
from .plots import pyplot, save_figure

log = logging.getLogger(__name__)

REPEATS = 10  # permutations per state group
SALIENCY_FRAMES = 4  # test frames drawn with their saliency maps
IG_STEPS = 32  # integrated-gradients integration points per frame
BASELINES = ("blur", "black")
OCCLUSIONS = ("intact", "image_occluded", "state_occluded", "both_occluded")

# (group, how a state name is recognised): the first rule that matches a name wins
GROUP_RULES: tuple[tuple[str, Callable[[str], bool]], ...] = (
    ("joint positions", lambda n: n.endswith(("_pos", "_position", "_positions", "_angle", "_q"))),
    ("joint velocities", lambda n: n.endswith(("_vel", "_velocity", "_velocities", "_dq"))),
    ("joint efforts", lambda n: n.endswith(("_effort", "_efforts", "_torque", "_torques"))),
    ("gripper", lambda n: n.startswith("gripper") or "gripper" in n),
    ("end-effector pose", lambda n: n.startswith(("ee_", "eef_", "tool_", "tcp_", "end_effector"))),
)


# --- where it writes (kept here rather than in layout.py) --------------------------------------------

def metrics_path(dataset: str) -> Path:
    """One file per dataset, so that the DVC matrix's stages never write the same output."""
    return layout.METRICS / "explain" / f"{dataset}.json"


def plot_paths(dataset: str) -> dict[str, Path]:
    folder = layout.plots_dir(dataset)
    return {k: folder / f"explain_{k}.png" for k in ("modalities", "state", "saliency")}


def _g(x) -> float:
    """A float rounded to 6 significant digits (readable JSON; identical runs, identical files)."""
    return float(f"{float(x):.6g}")


def _gs(values) -> list[float]:
    return [_g(v) for v in np.asarray(values).ravel()]


# --- 1. modalities --------------------------------------------------------------------------------

@torch.no_grad()
def fusion_predict(fusion: torch.nn.Module, image_pred: np.ndarray, state_pred: np.ndarray) -> np.ndarray:
    """The fusion CNN's (standardised) prediction for these inputs, (N, A); 1-row inputs broadcast."""
    from .fusion import stack_inputs

    image_pred, state_pred = np.broadcast_arrays(np.atleast_2d(image_pred), np.atleast_2d(state_pred))
    fusion.eval()
    return fusion(torch.from_numpy(stack_inputs(image_pred, state_pred))).numpy()


def occlusion_means(image_pred: np.ndarray, state_pred: np.ndarray, train: np.ndarray) -> dict[str, np.ndarray]:
    """Each fusion channel's occlusion value: its mean over the train rows (out-of-fold predictions)."""
    if not train.any():
        raise ContractError("no train rows: cannot compute the occlusion means")
    return {"image": image_pred[train].mean(0).astype(np.float32), "state": state_pred[train].mean(0).astype(np.float32)}


def occluded_predictions(fusion, image_pred: np.ndarray, state_pred: np.ndarray, means: dict) -> dict[str, np.ndarray]:
    """The fusion's predictions with neither, one or both inputs replaced by its mean (keys: OCCLUSIONS)."""
    img_mean = np.broadcast_to(means["image"], image_pred.shape)
    st_mean = np.broadcast_to(means["state"], state_pred.shape)
    return {
        "intact": fusion_predict(fusion, image_pred, state_pred),
        "image_occluded": fusion_predict(fusion, img_mean, state_pred),
        "state_occluded": fusion_predict(fusion, image_pred, st_mean),
        "both_occluded": fusion_predict(fusion, img_mean, st_mean),
    }


def modality_occlusion(fusion, means: dict[str, np.ndarray], image_pred: np.ndarray, state_pred: np.ndarray,
                       target: np.ndarray, action_names: list[str]) -> dict:
    """Test MSE per action dimension (and their mean) intact and with each input occluded.

    `means`: occlusion_means (of the train rows); `image_pred`, `state_pred`, `target`: (N, A)
    over the test rows."""
    preds = occluded_predictions(fusion, image_pred, state_pred, means)
    mse = {}
    for name, p in preds.items():
        per_dim = ((p - target) ** 2).mean(0)
        mse[name] = {"mean": _g(per_dim.mean()), "per_dimension": dict(zip(action_names, _gs(per_dim)))}
    return {
        "occlusion": "input replaced by its mean over the train rows' out-of-fold predictions",
        "train_means": {k: dict(zip(action_names, _gs(v))) for k, v in means.items()},
        "mse": mse,
        "mse_increase": {k: _g(mse[k]["mean"] - mse["intact"]["mean"]) for k in OCCLUSIONS[1:]},
    }


# --- 2. state groups ------------------------------------------------------------------------------

def state_groups(state_names: list[str]) -> dict[str, list[int]]:
    """Named groups of state dimensions (indices into `state_names`), in first-seen order.

    Names follow GROUP_RULES (`*_pos`, `*_vel`, `*_effort`, `gripper*`, `ee_*`/`tool_*`/...); a
    name no rule recognises is a group of its own, so any dataset's names give a valid grouping."""
    groups: dict[str, list[int]] = {}
    for i, name in enumerate(state_names):
        lower = str(name).lower()
        label = next((g for g, rule in GROUP_RULES if rule(lower)), str(name))
        groups.setdefault(label, []).append(i)
    return groups


def group_columns(indices, n_states: int, history: int) -> np.ndarray:
    """Columns of `windows.state_features` that belong to these state dimensions: every lag in
    the window (column lag*S + s) and every step-to-step difference (H*S + lag*S + s)."""
    idx = np.asarray(indices, int)
    if idx.size and (idx.min() < 0 or idx.max() >= n_states):
        raise ValueError(f"state indices {idx.tolist()} outside 0..{n_states - 1}")
    lags = [lag * n_states + idx for lag in range(history)]
    diffs = [history * n_states + lag * n_states + idx for lag in range(history - 1)] if history > 1 else []
    return np.sort(np.concatenate(lags + diffs)).astype(int)


def _as_outputs(pred) -> dict[str, np.ndarray]:
    return pred if isinstance(pred, dict) else {"model": pred}


def _mse(pred: np.ndarray, y: np.ndarray) -> float:
    return float(((np.asarray(pred, np.float64) - y) ** 2).mean())


def group_permutation_importance(predict: Callable, x: np.ndarray, y: np.ndarray, groups: dict[str, np.ndarray],
                                 *, n_repeats: int = REPEATS, seed: int = 0) -> dict[str, dict]:
    """MSE increase when each group of columns of `x` is permuted (rows shuffled jointly).

    `predict(x)` returns an (N, A) array, or a dict of them (several outputs scored on the same
    permutations, e.g. the state model and the headline fusion); the result has one entry per output:
    {"baseline_mse", "groups": {name: {"mse_increase_mean", "mse_increase_std", "mse_increases"}}}.
    The protocol is scikit-learn's permutation_importance (see the module docstring)."""
    x = np.asarray(x)
    y = np.asarray(y, np.float64)
    base = {k: _mse(p, y) for k, p in _as_outputs(predict(x)).items()}
    group_seed = np.random.RandomState(seed).randint(np.iinfo(np.int32).max + 1)  # as sklearn: one for all
    increases: dict[str, dict[str, list[float]]] = {k: {} for k in base}
    for name, cols in groups.items():
        cols = np.asarray(cols, int)
        rng = np.random.RandomState(group_seed)
        permuted = x.copy()
        order = np.arange(len(x))
        for k in base:
            increases[k][name] = []
        for _ in range(n_repeats):
            rng.shuffle(order)
            permuted[:, cols] = permuted[order][:, cols]
            for k, p in _as_outputs(predict(permuted)).items():
                increases[k][name].append(_mse(p, y) - base[k])
    out = {}
    for k in base:
        out[k] = {"baseline_mse": base[k], "groups": {
            name: {"mse_increase_mean": float(np.mean(v)), "mse_increase_std": float(np.std(v)), "mse_increases": v}
            for name, v in increases[k].items()}}
    return out


def state_importance(state_model, fusion, windows, image_pred: np.ndarray, *, n_repeats: int = REPEATS,
                     seed: int = 0) -> dict:
    """Group permutation importance of the state model on the test rows, and through the fusion.
    `image_pred`: the image model's predictions of every row of `windows` (which may hold the
    test rows only, as the stage reads them)."""
    from .windows import state_features

    norm = windows.norm
    names = norm["state_names"]
    history = int(norm["state_history"])
    test = windows.mask("test")
    x = state_features(windows.state[test], history)
    groups = state_groups(names)
    columns = {g: group_columns(idx, len(names), history) for g, idx in groups.items()}
    image_test = image_pred[test]

    def predict(features):
        s = np.asarray(state_model.predict(features), np.float32).reshape(len(features), -1)
        return {"state_model": s, "headline": fusion_predict(fusion, image_test, s)}

    result = group_permutation_importance(predict, x, windows.target[test], columns, n_repeats=n_repeats, seed=seed)
    state = result["state_model"]
    ranked = sorted(groups, key=lambda g: -state["groups"][g]["mse_increase_mean"])
    summary = {}
    for g in ranked:
        summary[g] = {
            "states": [names[i] for i in groups[g]], "columns": int(len(columns[g])),
            "mse_increase_mean": _g(state["groups"][g]["mse_increase_mean"]),
            "mse_increase_std": _g(state["groups"][g]["mse_increase_std"]),
            "headline_mse_increase_mean": _g(result["headline"]["groups"][g]["mse_increase_mean"]),
            "headline_mse_increase_std": _g(result["headline"]["groups"][g]["mse_increase_std"]),
        }
    return {
        "protocol": ("sklearn.inspection.permutation_importance's, by hand for groups: all lags of a group's "
                     "states and their differences permuted together over the test rows; importance = MSE increase"),
        "n_repeats": n_repeats, "seed": seed, "rows": int(test.sum()),
        "baseline_mse": _g(state["baseline_mse"]), "headline_baseline_mse": _g(result["headline"]["baseline_mse"]),
        "ranking": ranked, "groups": summary,
    }


# --- 3. image saliency ----------------------------------------------------------------------------

def preprocess_float(pre, x: torch.Tensor) -> torch.Tensor:
    """`backbones.Preprocess` on a float NCHW tensor in 0..255, differentiable (for gradients)."""
    from torchvision.transforms import InterpolationMode
    from torchvision.transforms.v2 import functional as F

    x = F.resize(x, [pre.resize], interpolation=InterpolationMode(pre.interpolation), antialias=True)
    x = F.center_crop(x, [pre.crop])
    mean = torch.tensor(pre.mean, dtype=x.dtype, device=x.device)[:, None, None]
    std = torch.tensor(pre.std, dtype=x.dtype, device=x.device)[:, None, None]
    return (x / 255.0 - mean) / std


class FrameTModel(torch.nn.Module):
    """The headline image model as a function of frame t's pixels, (B, 3, H, W) float 0..255, with
    the embeddings of frames t-2 and t-1 given (`context`, (B, FRAMES - 1, dim)): (B, A)."""

    def __init__(self, embedder, head):
        super().__init__()
        self.embedder, self.head = embedder, head

    def embed(self, pixels: torch.Tensor) -> torch.Tensor:
        x = preprocess_float(self.embedder.preprocess, pixels)
        return self.embedder.model(x.contiguous(memory_format=self.embedder.memory_format))

    def forward(self, pixels: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([context, self.embed(pixels)[:, None]], dim=1))


class _Projected(torch.nn.Module):
    """A scalar per example: the model's output projected on that example's direction (B, A)."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, x, context, direction):
        return (self.model(x, context) * direction).sum(1)


def baseline_for(frame: torch.Tensor, kind: str) -> torch.Tensor:
    """The integrated-gradients baseline of float frames (B, 3, H, W): a strong Gaussian blur
    (sigma = 1/16 of the short side: objects and edges gone, colours and lighting kept) or black."""
    if kind == "black":
        return torch.zeros_like(frame)
    if kind != "blur":
        raise ValueError(f"baseline {kind!r}: expected one of {BASELINES}")
    from torchvision.transforms.v2 import functional as F

    sigma = max(1.0, min(frame.shape[-2:]) / 16)
    k = int(2 * round(3 * sigma) + 1)
    k = min(k, 2 * ((min(frame.shape[-2:]) - 1) // 2) + 1)  # an odd kernel no larger than the frame
    return F.gaussian_blur(frame, [k, k], [sigma, sigma])


def float_image_model(embedder, head):
    """Put the embedder and head in fp32, eval mode, frozen; returns the device they run on."""
    embedder.model = embedder.model.float().eval().requires_grad_(False)
    embedder.dtype = torch.float32
    head.to(embedder.device).float().eval().requires_grad_(False)
    return embedder.device


def saliency_maps(embedder, head, frames: np.ndarray, *, target: int | str = "prediction", baseline: str = "blur",
                  n_steps: int = IG_STEPS, batch_size: int = 32) -> tuple[np.ndarray, list[dict]]:
    """Integrated-gradients maps over frame t for each window of `frames` (K, FRAMES, H, W, 3) uint8.

    Returns maps (K, H, W) (attribution summed over channels, signed) and per window: the prediction
    (standardised, fp32 float path), the attributed scalar at the frame and at the baseline, IG's
    convergence delta (|sum of attributions - (scalar at frame - scalar at baseline)|, completeness)
    and how far the float path's prediction is from the embedder's own (the uint8 preprocessing at
    its own precision, as featurize computed the features the head was trained on)."""
    from captum.attr import IntegratedGradients

    frames = np.asarray(frames)
    if frames.ndim != 5 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be (K, FRAMES, H, W, 3) uint8, got {frames.shape}")
    k, n_frames, h, w, _ = frames.shape
    flat = torch.from_numpy(np.ascontiguousarray(frames.reshape(k * n_frames, h, w, 3))).permute(0, 3, 1, 2)
    with torch.no_grad():  # what the stage's own embedder gives, before it is put in fp32
        z_native = torch.from_numpy(embedder.embed(flat)).float().reshape(k, n_frames, -1)
        pred_native = head.to(z_native.device)(z_native)
    device = float_image_model(embedder, head)
    model = FrameTModel(embedder, head)
    pixels = flat.to(device).float()
    with torch.no_grad():
        z = model.embed(pixels).reshape(k, n_frames, -1)  # every frame, fp32 float path
        pred = head(z)
    context = z[:, :-1].contiguous()
    x = pixels.reshape(k, n_frames, 3, h, w)[:, -1].contiguous()
    if isinstance(target, str):
        if target != "prediction":
            raise ValueError(f"target {target!r}: expected 'prediction' or an action dimension")
        direction = pred / pred.norm(dim=1, keepdim=True).clamp_min(1e-8)
    else:
        direction = torch.nn.functional.one_hot(torch.full((k,), int(target)), pred.shape[1]).to(pred)
    scalar = _Projected(model)
    base = baseline_for(x, baseline)
    attr = IntegratedGradients(scalar).attribute(x, baselines=base, additional_forward_args=(context, direction),
                                                 n_steps=n_steps, internal_batch_size=batch_size)
    with torch.no_grad():
        ends = scalar(torch.cat([x, base]), context.repeat(2, 1, 1), direction.repeat(2, 1)).cpu().numpy()
    maps = attr.sum(1).detach().cpu().numpy().astype(np.float32)
    info = []
    for i in range(k):
        total = float(attr[i].double().sum())
        info.append({
            "prediction": _gs(pred[i].cpu().numpy()),
            "scalar_at_frame": _g(ends[i]), "scalar_at_baseline": _g(ends[k + i]),
            "attribution_sum": _g(total), "convergence_delta": _g(abs(total - (ends[i] - ends[k + i]))),
            "max_abs_diff_vs_embedder_path": _g((pred[i].cpu() - pred_native[i].cpu()).abs().max()),
        })
    return maps, info


def choose_frames(windows, n: int, seed: int) -> np.ndarray:
    """`n` test window rows to draw (seeded, sorted): one step from each of up to `n` distinct test
    episodes, then more steps of those if there are fewer; steps with a real history
    (t >= FRAMES - 1, not padded) first."""
    from .windows import FRAMES

    rng = np.random.default_rng(seed)
    test = np.flatnonzero(windows.mask("test"))
    if not len(test):
        raise ContractError("no test rows to explain")
    episodes = np.unique(windows.episode[test])
    chosen = rng.choice(episodes, size=min(n, len(episodes)), replace=False)
    rows = []
    for e in chosen:
        idx = test[windows.episode[test] == e]
        full = idx[windows.step[idx] >= FRAMES - 1]
        rows.append(int(rng.choice(full if len(full) else idx)))
    if len(rows) < n:  # fewer test episodes than frames wanted: more steps of the same ones
        rest = np.setdiff1d(test, rows)
        rest = np.concatenate([rng.permutation(rest[windows.step[rest] >= FRAMES - 1]),
                               rng.permutation(rest[windows.step[rest] < FRAMES - 1])])
        rows += rest[: n - len(rows)].tolist()
    return np.sort(np.asarray(rows, int))


def read_frames(raw_dir, frame_rows: np.ndarray) -> np.ndarray:
    """Decoded frames (K, FRAMES, H, W, 3) uint8 for global rows (K, FRAMES) of the steps parts."""
    from .contract import decode_image, take_images

    decoded = {row: decode_image(b) for row, b in take_images(raw_dir, frame_rows).items()}
    return np.stack([[decoded[int(r)] for r in rows] for rows in frame_rows])


# --- plots ----------------------------------------------------------------------------------------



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


# --- the stage ------------------------------------------------------------------------------------

def explain_headline(dataset: str, *, backbone: str, regressor: str, seed: int, n_repeats: int = REPEATS,
                     n_frames: int = SALIENCY_FRAMES, n_steps: int = IG_STEPS, baseline: str = "blur") -> dict:
    """Everything the explain stage computes and writes for one dataset; returns the JSON written."""
    from .crossfit import read_preds
    from .policy import HeadlinePolicy
    from .windows import read_window_index, read_windows

    torch.manual_seed(seed)
    d = dataset
    policy = HeadlinePolicy.from_pretrained(layout.headline_dir(d))
    m = policy.manifest
    if (m["backbone"], m["regressor"]) != (backbone, regressor):
        raise ContractError(f"{layout.headline_dir(d)}: holds {m['backbone']}+{m['regressor']}, params say "
                            f"{backbone}+{regressor}; run `dvc repro` (export writes it)")
    # the windows of the test rows only; the image and state predictions of every row are read
    # once, for the occlusion means over the train rows, then cut to the test rows
    index = read_window_index(layout.windows_dir(d))
    test_rows = np.flatnonzero(index.mask("test"))  # their global row numbers
    windows = read_windows(layout.windows_dir(d), split="test")
    image_pred, state_pred = (read_preds(layout.preds_path(d, model), index)[0]
                              for model in (layout.image_model(backbone), layout.state_model(regressor)))
    means = occlusion_means(image_pred, state_pred, index.mask("train"))
    image_pred, state_pred = image_pred[test_rows], state_pred[test_rows]
    fusion_pred, _ = read_preds(layout.preds_path(d, layout.fusion_model(backbone, regressor)), windows, split="test")
    names = windows.norm["action_names"]
    pair = layout.pair(backbone, regressor)
    clock = time.perf_counter()

    modalities = modality_occlusion(policy.fusion, means, image_pred, state_pred, windows.target, names)
    intact = occluded_predictions(policy.fusion, image_pred, state_pred, means)["intact"]
    modalities["max_abs_diff_vs_fusion_preds"] = _g(np.abs(intact - fusion_pred).max())
    t_mod = time.perf_counter()

    state = state_importance(policy.state_model, policy.fusion, windows, image_pred, n_repeats=n_repeats, seed=seed)
    t_state = time.perf_counter()

    rows = choose_frames(windows, n_frames, seed)
    frames = read_frames(layout.raw_dir(d), windows.frame_rows[rows])
    features = m["features"]
    maps, per_frame = saliency_maps(policy.embedder, policy.head, frames, baseline=baseline, n_steps=n_steps)
    if maps.shape != frames.shape[:1] + frames.shape[2:4] or not np.isfinite(maps).all():
        raise ContractError(f"{d}: saliency maps of shape {maps.shape} are not finite frame-sized maps")  # a bug guard
    for r, info in zip(rows, per_frame):
        info.update({"row": int(test_rows[r]), "episode": int(windows.episode[r]), "step": int(windows.step[r]),
                     "frame_rows": windows.frame_rows[r].tolist(), "target": _gs(windows.target[r])})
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
    write_json(metrics_path(d), result)
    plots = plot_paths(d)
    plot_modalities(modalities, f"{d}: headline {pair}, test MSE with an input replaced by its train mean",
                    plots["modalities"])
    plot_state_importance(state, f"{d}: {regressor} state model, permutation importance of state groups (test)",
                          plots["state"])
    labels = [f"ep {f['episode']} t={f['step']}" for f in per_frame]
    plot_saliency(frames, maps, labels, f"{d}: {backbone} image model, integrated gradients ({baseline} baseline)",
                  plots["saliency"])
    timing.record(modalities_s=round(t_mod - clock, 3), state_s=round(t_state - t_mod, 3),
                  saliency_s=round(t_sal - t_state, 3), plots_s=round(time.perf_counter() - t_sal, 3))
    log.info("%s/%s: MSE intact %.4g, image occluded %.4g, state occluded %.4g; top state group %s",
             d, pair, modalities["mse"]["intact"]["mean"], modalities["mse"]["image_occluded"]["mean"],
             modalities["mse"]["state_occluded"]["mean"], state["ranking"][0])
    return result
