"""Model 3: late fusion. A small 1-D CNN reads the image and state models' predictions as
2 channels over the action dimensions and outputs the final (standardised) action.

It is fitted on out-of-fold predictions only (`crossfit` made them), so it never learns from a
prediction made on a row that produced model had been fitted on.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .atomic import atomic_path
from .training import Fitted, fit, predict
from .windows import Windows


class FusionCNN(nn.Module):
    def __init__(self, *, action_dim: int, channels: int, kernel_size: int):
        super().__init__()
        self.config = {"action_dim": action_dim, "channels": channels, "kernel_size": kernel_size}
        pad = kernel_size // 2
        self.conv = nn.Sequential(
            nn.Conv1d(2, channels, kernel_size, padding=pad), nn.ReLU(),
            nn.Conv1d(channels, channels, kernel_size, padding=pad), nn.ReLU(),
        )
        self.out = nn.Linear(channels * action_dim, action_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, 2, A): channel 0 the image model's prediction, channel 1 the state model's."""
        return self.out(self.conv(x).flatten(1))

    def save(self, path, info: dict | None = None) -> None:
        with atomic_path(path) as tmp:
            torch.save({"config": self.config, "state_dict": self.state_dict(), "info": info or {}}, tmp)

    @classmethod
    def load(cls, path) -> tuple[FusionCNN, dict]:
        saved = torch.load(path, map_location="cpu", weights_only=True)
        model = cls(**saved["config"])
        model.load_state_dict(saved["state_dict"])
        return model.eval(), saved["info"]


def stack_inputs(image_pred: np.ndarray, state_pred: np.ndarray) -> np.ndarray:
    return np.stack([image_pred, state_pred], axis=1).astype(np.float32)


class FusionModel:
    def __init__(self, image_pred: np.ndarray, state_pred: np.ndarray, windows: Windows, hp):
        self.x = torch.from_numpy(stack_inputs(image_pred, state_pred))
        self.target = torch.from_numpy(np.array(windows.target))
        self.hp = hp

    def _forward(self, model, idx):
        return model(self.x[torch.from_numpy(np.asarray(idx))])

    def fit(self, train_rows, val_rows, seed) -> Fitted:
        torch.manual_seed(seed)
        model = FusionCNN(action_dim=self.target.shape[1], channels=self.hp.channels, kernel_size=self.hp.kernel_size)
        return fit(model, self._forward, self.target, train_rows, val_rows, hp=self.hp, seed=seed)

    def predict(self, fitted: Fitted, rows):
        return predict(fitted.model, self._forward, rows)
