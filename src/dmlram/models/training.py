"""Seeded mini-batch training with early stopping on the validation episodes, shared by the
image head and the fusion CNN, with the curves logged by dvclive."""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

HEADER_KEY = "dmlram"  # the one metadata key of a saved module's safetensors header


class SavedModule(nn.Module):
    """A module that saves beside itself what rebuilds it: `self.config` (its constructor's
    keyword arguments), its weights, and a description (`info`) in one safetensors file (the
    config and info as JSON in its header); `load` returns (module in eval mode, info). No
    pickle: loading a file runs no code from it. The header holds one metadata key: safetensors
    writes its metadata map in hash order, so several keys would give other bytes on each save
    (and DVC would see a changed model where none changed)."""

    config: dict
    FORMAT = "dmlram.module/1"

    def save(self, path, info: dict | None = None) -> None:
        import json

        from safetensors.torch import save_file

        from dmlram.core.atomic import atomic_path

        tensors = {k: v.detach().contiguous() for k, v in self.state_dict().items()}
        header = json.dumps({"format": self.FORMAT, "config": self.config, "info": info or {}})
        with atomic_path(path) as tmp:
            save_file(tensors, str(tmp), metadata={HEADER_KEY: header})

    @classmethod
    def load(cls, path):
        import json

        from safetensors import SafetensorError, safe_open

        from dmlram.core.errors import ContractError

        try:
            with safe_open(str(path), framework="pt") as f:
                header = json.loads((f.metadata() or {}).get(HEADER_KEY, "{}"))
                state = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 - safe_open has no items()
        except (SafetensorError, OSError, ValueError) as exc:
            raise ContractError(f"{path}: not a model file this project wrote ({exc}); run `dvc repro`") from exc
        if header.get("format") != cls.FORMAT:
            raise ContractError(f"{path}: format {header.get('format')!r}, expected {cls.FORMAT!r}; run `dvc repro` to rewrite it")
        model = cls(**header["config"])
        model.load_state_dict(state)
        return model.eval(), header["info"]


def robust_standardiser(store, windows, rows: np.ndarray, last_only: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std of the embeddings of the frames of window `rows` (each distinct frame once;
    `last_only`: frame t of each window only), the frames a model is fitted on, reduced a part
    at a time in float64 (neither the windows nor the embeddings are ever held whole; an episode
    never spans two parts, so a frame is counted in one part only), with (nearly) constant
    columns, e.g. dead ReLUs, floored so they cannot blow up on other rows."""
    from dmlram.data.windows import Moments

    m = Moments()
    part = windows.part_of(rows)
    for k in np.unique(part):
        frame_rows = windows.take(rows[part == k])["frame_rows"]
        frames = np.unique(frame_rows[:, -1:] if last_only else frame_rows)
        frame_part = store.part_of(frames)
        for j in np.unique(frame_part):
            m.add(store.take(frames[frame_part == j]))
    std = m.std(ddof=1)
    std = np.maximum(std, 0.1 * max(float(np.median(std)), 1e-8))
    return torch.from_numpy(m.mean.astype(np.float32)), torch.from_numpy(std.astype(np.float32))


def project_windows(model: nn.Module, store, frame_rows: np.ndarray) -> torch.Tensor:
    """(B, FRAMES, width): `model.project_frames` (the same projection its forward applies) of
    each window's frames, each distinct frame of the batch computed once (consecutive windows
    share two of three)."""
    uniq, inverse = np.unique(frame_rows, return_inverse=True)
    frames = torch.from_numpy(store.take(uniq)).float()
    return model.project_frames(frames)[torch.from_numpy(inverse.reshape(frame_rows.shape))]


class AdamW:
    """torch.optim.AdamW's update as it runs on CPU tensors (its single-tensor path: decoupled
    weight decay, no amsgrad, betas 0.9/0.999, eps 1e-8), written out because torch's optimizers
    import torch._dynamo on their first call (3.6 s on a 2-core AMD EPYC, in every process and
    forked worker that trains) only to mark themselves as not compilable. The same operations in
    the same order: tests/test_training.py checks it against torch.optim.AdamW bit for bit."""

    def __init__(self, params, *, lr: float, weight_decay: float, betas=(0.9, 0.999), eps: float = 1e-8):
        self.params = [p for p in params if p.requires_grad]
        self.lr, self.weight_decay, (self.beta1, self.beta2), self.eps = lr, weight_decay, betas, eps
        self.exp_avg = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.steps = [0] * len(self.params)  # per parameter, as torch counts (a parameter without a gradient waits)

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        for i, p in enumerate(self.params):
            if p.grad is None:
                continue
            grad, exp_avg, exp_avg_sq = p.grad, self.exp_avg[i], self.exp_avg_sq[i]
            self.steps[i] += 1
            step = float(self.steps[i])
            p.mul_(1 - self.lr * self.weight_decay)
            exp_avg.lerp_(grad, 1 - self.beta1)
            exp_avg_sq.mul_(self.beta2).addcmul_(grad, grad, value=1 - self.beta2)
            bias_correction1 = 1 - self.beta1 ** step
            bias_correction2 = 1 - self.beta2 ** step
            step_size = self.lr / bias_correction1
            denom = (exp_avg_sq.sqrt() / bias_correction2 ** 0.5).add_(self.eps)
            p.addcdiv_(exp_avg, denom, value=-step_size)


@dataclass
class Fitted:
    model: nn.Module
    best_epoch: int
    best_val: float
    history: list[dict] = field(default_factory=list)  # per epoch: train_loss, val_loss

    def summary(self) -> dict:
        return {"best_epoch": self.best_epoch, "best_val_loss": self.best_val, "epochs_run": len(self.history)}


# take(rows) -> a batch: a dict of the rows' arrays, "target" (standardised actions) among them;
# forward(model, batch) -> the model's (B, A) prediction for it
Take = Callable[[np.ndarray], dict]
Forward = Callable[[nn.Module, dict], torch.Tensor]


def fit(
    model: nn.Module,
    forward: Forward,
    take: Take,
    train_idx: np.ndarray,
    val_idx: np.ndarray,
    *,
    hp,
    seed: int,
    order: Callable[[np.random.Generator, np.ndarray], np.ndarray] | None = None,
) -> Fitted:
    """Train `model` on rows `train_idx` (MSE on each batch's target), keep the weights of the
    epoch with the lowest validation loss, stop after `hp.patience` epochs without improvement.
    Rows are read a batch at a time through `take` (a WindowStore and a FrameStore behind it, or
    arrays in memory). `order` gives each epoch's row order (default: a permutation;
    parts.buffered_order for data read part by part)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    opt = AdamW(model.parameters(), lr=hp.lr, weight_decay=hp.weight_decay)
    loss_fn = nn.MSELoss()
    best, best_epoch, best_state, history, waited = float("inf"), 0, None, [], 0
    for epoch in range(hp.epochs):
        model.train()
        epoch_rows = order(rng, train_idx) if order else rng.permutation(train_idx)
        total = 0.0
        for start in range(0, len(epoch_rows), hp.batch_size):
            idx = epoch_rows[start:start + hp.batch_size]
            batch = take(idx)
            opt.zero_grad()
            loss = loss_fn(forward(model, batch), torch.from_numpy(batch["target"]))
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        val = evaluate_loss(model, forward, take, val_idx)
        history.append({"epoch": epoch, "train_loss": total / len(epoch_rows), "val_loss": val})
        if val < best - 1e-6:
            best, best_epoch, best_state, waited = val, epoch, copy.deepcopy(model.state_dict()), 0
        else:
            waited += 1
            if waited >= hp.patience:
                break
    model.load_state_dict(best_state)
    model.eval()
    return Fitted(model, best_epoch, best, history)


def fit_on_frames(build: Callable[[], nn.Module], frames, windows, forward: Forward, train_rows: np.ndarray,
                  val_rows: np.ndarray, *, hp, seed: int, order=None) -> Fitted:
    """`fit` a network over frame embeddings (the image head, early fusion): built under `seed`
    (its initial weights), its `mean`/`std` buffers set from the frames of the rows it is fitted
    on (robust_standardiser), the rows read through `windows.take`."""
    torch.manual_seed(seed)
    model = build()
    mean, std = robust_standardiser(frames, windows, train_rows)
    model.mean.copy_(mean)
    model.std.copy_(std)
    return fit(model, forward, windows.take, train_rows, val_rows, hp=hp, seed=seed, order=order)


PREDICT_ROWS = 4096  # rows per prediction batch: what evaluation holds of the data at a time


@torch.no_grad()
def evaluate_loss(model, forward: Forward, take: Take, idx: np.ndarray) -> float:
    """MSE over rows idx, predicted in batches."""
    model.eval()
    preds, targets = [], []
    for s in range(0, len(idx), PREDICT_ROWS):
        batch = take(idx[s:s + PREDICT_ROWS])
        preds.append(forward(model, batch).numpy())
        targets.append(batch["target"])
    return float(nn.functional.mse_loss(torch.from_numpy(np.concatenate(preds)), torch.from_numpy(np.concatenate(targets))))


@torch.no_grad()
def predict(model, forward: Forward, take: Take, idx: np.ndarray) -> np.ndarray:
    model.eval()
    return np.concatenate([forward(model, take(idx[s:s + PREDICT_ROWS])).numpy() for s in range(0, len(idx), PREDICT_ROWS)]) \
        if len(idx) else np.zeros((0, 0), np.float32)


def log_curves(folder, fitted: Fitted, title: str) -> None:
    """Train and val loss per epoch in one dvclive custom plot (`<folder>/plots/custom/loss.json`),
    which dvc.yaml's top-level `plots` shows as one chart per model.

    The Live run is not ended: ending it writes a summary metrics.json into the folder, which
    `dvc plots` would then try to draw (and warn about). The summary (best epoch, best val loss)
    is saved beside the model instead.
    """
    from dvclive import Live

    live = Live(str(folder), dvcyaml=None, save_dvc_exp=False, report=None)
    live.log_plot("loss", fitted.history, x="epoch", y=["train_loss", "val_loss"], template="linear",
                  title=f"{title}: loss per epoch (refit on all train episodes)", y_label="MSE (standardised)")
