"""Model 1's trained part: a small head over the embeddings of frames t-2, t-1, t.

A shared linear projection embeds each frame (computed once per distinct frame in a batch),
the three projections are concatenated and an MLP maps them to the standardised action.
Embeddings are standardised with statistics of the frames of the rows it is fitted on.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from dmlram.data.parts import buffered_order
from dmlram.data.windows import FRAMES, last_frames
from dmlram.models.training import Fitted, SavedModule, fit_on_frames, predict, project_windows


class ImageHead(SavedModule):
    def __init__(self, *, dim: int, action_dim: int, hidden: int, dropout: float):
        super().__init__()
        self.config = {"dim": dim, "action_dim": action_dim, "hidden": hidden, "dropout": dropout}
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))
        self.project = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Dropout(dropout))
        self.mlp = nn.Sequential(nn.Linear(FRAMES * hidden, hidden), nn.ReLU(), nn.Dropout(dropout),
                                 nn.Linear(hidden, action_dim))

    def project_frames(self, embeddings: torch.Tensor) -> torch.Tensor:
        """(..., dim) raw embeddings -> (..., hidden): standardised, then the shared projection."""
        return self.project((embeddings - self.mean) / self.std)

    def from_projections(self, z: torch.Tensor) -> torch.Tensor:
        """(B, FRAMES, hidden) projected frames -> (B, A) standardised action."""
        return self.mlp(z.flatten(1))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """frames: (B, FRAMES, dim) raw embeddings. Training runs the same two steps, projecting
        each distinct frame of a batch once (training.project_windows)."""
        return self.from_projections(self.project_frames(frames))


class ImageModel:
    """Fit/predict over window rows, a batch at a time: frame rows and targets from a window
    store (windows.WindowStore; windows in memory serve rows the same way), embeddings from a
    features.FrameStore. Each epoch visits the feature parts `buffer_parts` at a time
    (parts.part_buffered_order), so both stores hold a bounded number of parts."""

    def __init__(self, frames, windows, hp, buffer_parts: int):
        self.frames = frames
        self.windows = windows
        self.action_dim = len(windows.norm["action_mean"])
        self.hp = hp
        self.order = buffered_order(frames.part_of(last_frames(windows)), buffer_parts)

    def _forward(self, model: ImageHead, batch: dict) -> torch.Tensor:
        return model.from_projections(project_windows(model, self.frames, batch["frame_rows"]))

    def fit(self, train_rows: np.ndarray, val_rows: np.ndarray, seed: int) -> Fitted:
        def build():
            return ImageHead(dim=self.frames.dim, action_dim=self.action_dim, hidden=self.hp.hidden, dropout=self.hp.dropout)

        return fit_on_frames(build, self.frames, self.windows, self._forward, train_rows, val_rows, hp=self.hp, seed=seed,
                             order=self.order)

    def predict(self, fitted: Fitted, rows: np.ndarray) -> np.ndarray:
        return predict(fitted.model, self._forward, self.windows.take, rows)
