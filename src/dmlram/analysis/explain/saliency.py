"""3. Image saliency: integrated gradients of the headline image model (frozen backbone + trained
head) with respect to frame t's pixels, and the test frames they are drawn on."""

from __future__ import annotations

import numpy as np
import torch

from dmlram.analysis.explain.rounding import sig6, sig6_list
from dmlram.core.errors import ContractError

SALIENCY_FRAMES = 4  # test frames drawn with their saliency maps


IG_STEPS = 32  # integrated-gradients integration points per frame


BASELINES = ("blur", "black")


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
            "prediction": sig6_list(pred[i].cpu().numpy()),
            "scalar_at_frame": sig6(ends[i]), "scalar_at_baseline": sig6(ends[k + i]),
            "attribution_sum": sig6(total), "convergence_delta": sig6(abs(total - (ends[i] - ends[k + i]))),
            "max_abs_diff_vs_embedder_path": sig6((pred[i].cpu() - pred_native[i].cpu()).abs().max()),
        })
    return maps, info


def choose_frames(windows, n: int, seed: int) -> np.ndarray:
    """`n` test window rows to draw (seeded, sorted): one step from each of up to `n` distinct test
    episodes, then more steps of those if there are fewer; steps with a real history
    (t >= FRAMES - 1, not padded) first."""
    from dmlram.data.windows import FRAMES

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
    from dmlram.data.contract import decode_image, take_images

    decoded = {row: decode_image(b) for row, b in take_images(raw_dir, frame_rows).items()}
    return np.stack([[decoded[int(r)] for r in rows] for rows in frame_rows])
