"""Many small networks of one architecture fitted as one batched model (issue "twenty minutes down
to ten"): every (backbone, replicate, fold or refit) of a stage is a *member*, with its own
initial weights (its seed), its own rows, its own epoch order and dropout masks (its own
generators), and its own early stopping; a step runs every member's mini-batch in one batched
matrix product (`torch.bmm` over a leading member dimension), so a stage pays one Python step
for all its members instead of one per member.

A member is exactly what it would be alone: nothing it computes reads another member's rows or
weights, a member whose epoch has run out of batches (or that has stopped early) is masked out of
the update (its weights, AdamW moments and step count stay as they are), and a stopped member
keeps its best epoch's weights. So `fit_members([m])` and member m of `fit_members(all)` follow
the same curve up to float noise (tests/test_ensemble.py).

`BatchedMLP` is the image head's shape (a shared per-frame projection, then an MLP over the
frames; `dmlram.models.image.ImageHead`) with a member dimension, `BatchedFusionCNN` the late
fusion's (`dmlram.models.fusion.FusionCNN`); `unstack` gives each member back as the plain
module for saving, export and the closed loop.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from dmlram.models.training import Fitted

Take = Callable[[np.ndarray], dict]  # rows -> {"x": (B, ...) float32 inputs, "target": (B, A) float32}


@dataclass
class Member:
    """One network to fit: `take` reads its rows (its own stores), `order` its epoch order."""

    train_rows: np.ndarray
    val_rows: np.ndarray
    seed: int
    take: Take
    order: Callable[[np.random.Generator, np.ndarray], np.ndarray] | None = None
    mean: np.ndarray | None = None  # the standardiser of its inputs (robust_standardiser of its train rows)
    std: np.ndarray | None = None


@dataclass
class MemberFit:
    best_epoch: int
    best_val: float
    history: list[dict] = field(default_factory=list)

    def summary(self) -> dict:
        return {"best_epoch": self.best_epoch, "best_val_loss": self.best_val, "epochs_run": len(self.history)}


class BatchedMLP(torch.nn.Module):
    """M image heads side by side: x (M, B, FRAMES, dim) -> (M, B, A). Per member: standardise,
    Linear(dim, hidden) + ReLU + dropout on each frame, concatenate the frames, Linear + ReLU +
    dropout, Linear to the action; member m's weights are initialised as ImageHead's under seed m."""

    def __init__(self, heads: list[torch.nn.Module], dropout: float):
        super().__init__()
        stack = lambda get: torch.nn.Parameter(torch.stack([get(h).detach().clone() for h in heads]))  # noqa: E731
        self.w1, self.b1 = stack(lambda h: h.project[0].weight.T), stack(lambda h: h.project[0].bias)
        self.w2, self.b2 = stack(lambda h: h.mlp[0].weight.T), stack(lambda h: h.mlp[0].bias)
        self.w3, self.b3 = stack(lambda h: h.mlp[3].weight.T), stack(lambda h: h.mlp[3].bias)
        self.register_buffer("mean", torch.stack([h.mean for h in heads]))
        self.register_buffer("std", torch.stack([h.std for h in heads]))
        self.dropout = dropout
        self.action_dim = self.b3.shape[-1]

    def _drop(self, x: torch.Tensor, generators: list[torch.Generator] | None, lengths: list[int]) -> torch.Tensor:
        """Dropout with each member's own generator, drawn over its own rows only (padding rows
        draw nothing), so a member's masks are those it would draw alone."""
        if generators is None or not self.dropout:
            return x
        keep = torch.ones(x.shape, dtype=torch.bool)
        for i, (g, n) in enumerate(zip(generators, lengths)):
            if n:
                keep[i, :n] = torch.rand((n, *x.shape[2:]), generator=g) >= self.dropout
        return x * keep / (1 - self.dropout)

    def forward(self, x: torch.Tensor, generators: list[torch.Generator] | None = None,
                lengths: list[int] | None = None, which: torch.Tensor | None = None) -> torch.Tensor:
        """x: (M', B, FRAMES, dim) raw embeddings of members `which` (default all); with
        `generators` (training, one per row of x) dropout acts on the first `lengths[m]` rows."""
        m, b, frames, dim = x.shape
        pick = (lambda t: t) if which is None else (lambda t: t[which])  # noqa: E731
        lengths = [b] * m if lengths is None else lengths
        z = (x - pick(self.mean)[:, None, None]) / pick(self.std)[:, None, None]
        h = torch.relu(torch.baddbmm(pick(self.b1)[:, None], z.reshape(m, b * frames, dim), pick(self.w1)))
        h = self._drop(h.reshape(m, b, frames, -1), generators, lengths).reshape(m, b, -1)
        h = self._drop(torch.relu(torch.baddbmm(pick(self.b2)[:, None], h, pick(self.w2))), generators, lengths)
        return torch.baddbmm(pick(self.b3)[:, None], h, pick(self.w3))

    def unstack(self, heads: list[torch.nn.Module]) -> list[torch.nn.Module]:
        """Copy member m's weights into heads[m] (ImageHeads of the same config); returns them, in eval mode."""
        with torch.no_grad():
            for i, h in enumerate(heads):
                h.project[0].weight.copy_(self.w1[i].T)
                h.project[0].bias.copy_(self.b1[i])
                h.mlp[0].weight.copy_(self.w2[i].T)
                h.mlp[0].bias.copy_(self.b2[i])
                h.mlp[3].weight.copy_(self.w3[i].T)
                h.mlp[3].bias.copy_(self.b3[i])
                h.mean.copy_(self.mean[i])
                h.std.copy_(self.std[i])
        return [h.eval() for h in heads]


class BatchedFusionCNN(torch.nn.Module):
    """M late-fusion CNNs (dmlram.models.fusion.FusionCNN) side by side: x (M, B, 2, A) -> (M, B, A),
    every layer a batched product over the member dimension; no dropout."""

    def __init__(self, nets: list[torch.nn.Module]):
        super().__init__()
        stack = lambda get: torch.nn.Parameter(torch.stack([get(n).detach().clone() for n in nets]))  # noqa: E731
        first, second = nets[0].conv[0], nets[0].conv[2]
        self.members, self.channels, self.padding = len(nets), first.out_channels, first.padding[0]
        # (M, C, in, k): the member dimension leads, as MaskedAdamW masks it; grouped at forward
        self.c1w, self.c1b = stack(lambda n: n.conv[0].weight), stack(lambda n: n.conv[0].bias)
        self.c2w, self.c2b = stack(lambda n: n.conv[2].weight), stack(lambda n: n.conv[2].bias)
        self.ow, self.ob = stack(lambda n: n.out.weight.T), stack(lambda n: n.out.bias)
        self.action_dim = self.ob.shape[-1]
        assert second.padding[0] == self.padding

    def forward(self, x: torch.Tensor, generators=None, lengths=None, which: torch.Tensor | None = None) -> torch.Tensor:
        """x: (M', B, 2, A) of members `which` (default all)."""
        m, b, _, a = x.shape
        pick = (lambda t: t) if which is None else (lambda t: t[which])  # noqa: E731
        h = torch.relu(self._conv(x, pick(self.c1w), pick(self.c1b)))
        h = torch.relu(self._conv(h, pick(self.c2w), pick(self.c2b)))
        return torch.baddbmm(pick(self.ob)[:, None], h.reshape(m, b, self.channels * a), pick(self.ow))

    def _conv(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        """Each member's Conv1d (x (M, B, C_in, A), weight (M, C_out, C_in, k)) as one batched
        product over its unfolded windows: grouped convolutions are ~10x slower on CPU."""
        m, b, c_in, a = x.shape
        k = weight.shape[-1]
        windows = torch.nn.functional.pad(x, (self.padding, self.padding)).unfold(-1, k, 1)  # (M, B, C_in, A, k)
        windows = windows.permute(0, 1, 3, 2, 4).reshape(m, b * a, c_in * k)
        y = torch.baddbmm(bias[:, None], windows, weight.reshape(m, -1, c_in * k).transpose(1, 2))  # (M, B*A, C_out)
        return y.reshape(m, b, a, -1).transpose(2, 3)  # (M, B, C_out, A), as Conv1d lays it out

    def unstack(self, nets: list[torch.nn.Module]) -> list[torch.nn.Module]:
        with torch.no_grad():
            for i, n in enumerate(nets):
                n.conv[0].weight.copy_(self.c1w[i])
                n.conv[0].bias.copy_(self.c1b[i])
                n.conv[2].weight.copy_(self.c2w[i])
                n.conv[2].bias.copy_(self.c2b[i])
                n.out.weight.copy_(self.ow[i].T)
                n.out.bias.copy_(self.ob[i])
        return [n.eval() for n in nets]


class MaskedAdamW:
    """training.AdamW's update (decoupled weight decay, betas 0.9/0.999, eps 1e-8) on parameters
    with a leading member dimension, applied only to the members `active` marks: the others'
    weights, moments and step counts are left exactly as they were."""

    def __init__(self, params, members: int, *, lr: float, weight_decay: float, betas=(0.9, 0.999), eps: float = 1e-8):
        self.params = list(params)
        self.lr, self.weight_decay, (self.beta1, self.beta2), self.eps = lr, weight_decay, betas, eps
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]
        self.steps = torch.zeros(members, dtype=torch.float64)

    @torch.no_grad()
    def step(self, active: torch.Tensor) -> None:
        self.steps += active.double()
        step = self.steps.clamp(min=1)
        bias1, bias2 = 1 - self.beta1 ** step, 1 - self.beta2 ** step
        for p, m1, m2 in zip(self.params, self.exp_avg, self.exp_avg_sq):
            shape = (-1,) + (1,) * (p.dim() - 1)
            on = active.view(shape)
            grad = p.grad if p.grad is not None else torch.zeros_like(p)
            new_m1 = torch.lerp(m1, grad, 1 - self.beta1)
            new_m2 = m2 * self.beta2 + grad * grad * (1 - self.beta2)
            decayed = p * (1 - self.lr * self.weight_decay)
            step_size = (self.lr / bias1).float().view(shape)
            denom = new_m2.sqrt() / (bias2 ** 0.5).float().view(shape) + self.eps
            p.copy_(torch.where(on, decayed - step_size * new_m1 / denom, p))
            m1.copy_(torch.where(on, new_m1, m1))
            m2.copy_(torch.where(on, new_m2, m2))
            p.grad = None


PREDICT_ROWS = 512  # rows per member per prediction batch: M x 512 x FRAMES x dim floats at a time


def _stacked(members: list[Member], rows: list[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each member's batch of `rows[m]`, padded to the longest: (x (M, B, ...), target (M, B, A), mask (M, B)).
    A member with no rows this step reads nothing."""
    batches = {i: m.take(r) for i, (m, r) in enumerate(zip(members, rows)) if len(r)}
    width = max(len(r) for r in rows)
    first = next(iter(batches.values()))
    x = np.zeros((len(members), width, *first["x"].shape[1:]), np.float32)
    y = np.zeros((len(members), width, first["target"].shape[1]), np.float32)
    mask = np.zeros((len(members), width), np.float32)
    for i, b in batches.items():
        n = len(b["target"])
        x[i, :n], y[i, :n], mask[i, :n] = b["x"], b["target"], 1
    return torch.from_numpy(x), torch.from_numpy(y), torch.from_numpy(mask)


def _masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(M,) each member's MSE over its real rows (0 for a member with none)."""
    se = ((pred - target) ** 2).mean(-1) * mask
    return se.sum(1) / mask.sum(1).clamp(min=1)


@torch.no_grad()
def predict_members(model: torch.nn.Module, members: list[Member], rows: list[np.ndarray],
                    with_targets: bool = False, which: torch.Tensor | None = None):
    """Each member's (len(rows[m]), A) predictions of its rows, PREDICT_ROWS at a time (and its
    targets of them, `with_targets`); `which`: the model's members that `members` are (default all)."""
    model.eval()
    out, targets = [[] for _ in members], [[] for _ in members]
    for start in range(0, max((len(r) for r in rows), default=0), PREDICT_ROWS):
        chunk = [r[start:start + PREDICT_ROWS] for r in rows]
        if not any(len(c) for c in chunk):
            continue
        x, y, _ = _stacked(members, chunk)
        pred = model(x, which=which).numpy()
        for i, c in enumerate(chunk):
            out[i].append(pred[i, :len(c)])
            targets[i].append(y[i, :len(c)].numpy())
    width = model.action_dim
    preds = [np.concatenate(o) if o else np.zeros((0, width), np.float32) for o in out]
    if not with_targets:
        return preds
    return preds, [np.concatenate(t) if t else np.zeros((0, width), np.float32) for t in targets]


def fit_members(model: torch.nn.Module, members: list[Member], hp) -> list[MemberFit]:
    """Train every member (MSE on its batches), each keeping its best val epoch and stopping
    after `hp.patience` epochs without improvement, as training.fit does for one network. Each
    member's epoch order comes from np.random.default_rng(seed) (through `order`, default a
    permutation) and its dropout masks from torch.Generator seeded with it. The model ends with
    each member's best weights, in eval mode."""
    n = len(members)
    rngs = [np.random.default_rng(m.seed) for m in members]
    generators = [torch.Generator().manual_seed(m.seed) for m in members]
    opt = MaskedAdamW(model.parameters(), n, lr=hp.lr, weight_decay=hp.weight_decay)
    fits = [MemberFit(0, float("inf")) for _ in members]
    best = [p.detach().clone() for p in model.parameters()]
    running = np.ones(n, bool)
    waited = np.zeros(n, int)
    for epoch in range(hp.epochs):
        if not running.any():
            break
        model.train()
        live = np.flatnonzero(running)  # a stopped member is no longer computed at all
        orders = {i: members[i].order(rngs[i], members[i].train_rows) if members[i].order
                  else rngs[i].permutation(members[i].train_rows) for i in live}
        totals = np.zeros(n)
        for start in range(0, max(len(o) for o in orders.values()), hp.batch_size):
            step = [i for i in live if len(orders[i]) > start]  # members whose epoch still has a batch
            rows = [orders[i][start:start + hp.batch_size] for i in step]
            x, y, mask = _stacked([members[i] for i in step], rows)
            which = torch.as_tensor(step)
            loss = _masked_mse(model(x, [generators[i] for i in step], [len(r) for r in rows], which=which), y, mask)
            loss.sum().backward()  # members do not share a weight: each gets its own gradient
            active = torch.zeros(n, dtype=torch.bool)
            active[which] = True
            opt.step(active)
            totals[step] += loss.detach().double().numpy() * np.array([len(r) for r in rows])
        val = dict(zip(live, _val_losses(model, [members[i] for i in live], torch.as_tensor(live))))
        params = list(model.parameters())
        for i in live:
            fits[i].history.append({"epoch": epoch, "train_loss": totals[i] / len(orders[i]), "val_loss": float(val[i])})
            if val[i] < fits[i].best_val - 1e-6:
                fits[i].best_val, fits[i].best_epoch, waited[i] = float(val[i]), epoch, 0
                with torch.no_grad():
                    for b, p in zip(best, params):
                        b[i] = p[i]
            else:
                waited[i] += 1
                if waited[i] >= hp.patience:
                    running[i] = False  # frozen: never computed again, its best weights kept
    with torch.no_grad():
        for b, p in zip(best, model.parameters()):
            p.copy_(b)
    model.eval()
    return fits


def _val_losses(model: torch.nn.Module, members: list[Member], which: torch.Tensor) -> np.ndarray:
    preds, targets = predict_members(model, members, [m.val_rows for m in members], with_targets=True, which=which)
    return np.array([float(np.mean((p.astype(np.float64) - t) ** 2)) if len(t) else 0.0
                     for p, t in zip(preds, targets)])


def as_fitted(model: torch.nn.Module, fit: MemberFit) -> Fitted:
    """A member's result as training.Fitted (what the stages save and log), with its unstacked model."""
    return Fitted(model, fit.best_epoch, fit.best_val, fit.history)
