"""Model 1's trained part: a small head over the embeddings of frames t-2, t-1, t.

A shared linear projection embeds each frame (computed once per distinct frame in a batch),
the three projections are concatenated and an MLP maps them to the standardised action.
Embeddings are standardised with statistics of the frames of the rows it is fitted on.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .atomic import atomic_path
from .training import Fitted, fit, predict
from .windows import FRAMES, Windows


class ImageHead(nn.Module):
    def __init__(self, *, dim: int, action_dim: int, hidden: int, dropout: float):
        super().__init__()
        self.config = {"dim": dim, "action_dim": action_dim, "hidden": hidden, "dropout": dropout}
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))
        self.project = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Dropout(dropout))
        self.mlp = nn.Sequential(nn.Linear(FRAMES * hidden, hidden), nn.ReLU(), nn.Dropout(dropout),
                                 nn.Linear(hidden, action_dim))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """frames: (B, FRAMES, dim) raw embeddings."""
        z = self.project((frames - self.mean) / self.std)
        return self.mlp(z.flatten(1))

    def save(self, path, info: dict | None = None) -> None:
        """Config, weights and a description (`info`: features used, training summary) in one file."""
        with atomic_path(path) as tmp:
            torch.save({"config": self.config, "state_dict": self.state_dict(), "info": info or {}}, tmp)

    @classmethod
    def load(cls, path) -> tuple[ImageHead, dict]:
        saved = torch.load(path, map_location="cpu", weights_only=True)
        model = cls(**saved["config"])
        model.load_state_dict(saved["state_dict"])
        return model.eval(), saved["info"]


class ImageModel:
    """Fit/predict over window rows, given all frame embeddings of the dataset."""

    def __init__(self, embeddings: np.ndarray, windows: Windows, hp):
        self.emb = torch.from_numpy(np.array(embeddings, dtype=np.float32))  # writable copy
        self.rows = windows.frame_rows
        self.target = torch.from_numpy(np.array(windows.target))
        self.hp = hp

    def _forward(self, model: ImageHead, idx: np.ndarray) -> torch.Tensor:
        rows = torch.from_numpy(self.rows[idx])
        uniq, inverse = torch.unique(rows, return_inverse=True)  # each distinct frame projected once
        z = model.project((self.emb[uniq] - model.mean) / model.std)
        return model.mlp(z[inverse].flatten(1))

    def fit(self, train_rows: np.ndarray, val_rows: np.ndarray, seed: int) -> Fitted:
        torch.manual_seed(seed)
        model = ImageHead(dim=self.emb.shape[1], action_dim=self.target.shape[1], hidden=self.hp.hidden,
                          dropout=self.hp.dropout)
        frames = np.unique(self.rows[train_rows])
        model.mean.copy_(self.emb[frames].mean(0))
        std = self.emb[frames].std(0)
        # dims (nearly) constant on these frames, e.g. dead ReLUs, would blow up on others
        model.std.copy_(std.clamp_min(0.1 * float(std.median().clamp_min(1e-8))))
        return fit(model, self._forward, self.target, train_rows, val_rows, hp=self.hp, seed=seed)

    def predict(self, fitted: Fitted, rows: np.ndarray) -> np.ndarray:
        return predict(fitted.model, self._forward, rows)
