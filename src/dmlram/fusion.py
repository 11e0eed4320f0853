"""Model 3: fusion of the two modalities. Three strategies (params `fusion.compare`):

- `late` (the paper's): a small 1-D CNN reads the image and state models' predictions as 2
  channels over the action dimensions and outputs the final (standardised) action.
- `early`: one network over both modalities' inputs, no per-modality model in between: the
  embeddings of frames t-2, t-1, t (standardised, each projected by one shared linear layer, as
  in the image head) and the state model's input features (the standardised state window and its
  step-to-step differences, projected by another), concatenated, then an MLP.
- `hybrid`: the late CNN over the two predictions, whose output layer also sees a
  low-dimensional (`fusion.projection`) linear projection of frame t's embedding and of the state
  features: the predictions carry each modality's verdict, the projections what they left out.

Whatever reads the other models' predictions (late, hybrid) is fitted on their out-of-fold
predictions only (`crossfit` made them), so it never learns from a prediction made on a row the
producing model had been fitted on. All are trained with the same protocol: crossfit by episode
fold (out-of-fold on train, refit on all train for val and test), early stopping on val.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .training import Fitted, SavedModule, buffered_order, fit, predict, project_frames, robust_standardiser
from .windows import FRAMES, Windows


class FusionCNN(SavedModule):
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


class EarlyFusionNet(SavedModule):
    def __init__(self, *, dim: int, state_dim: int, action_dim: int, hidden: int, dropout: float):
        super().__init__()
        self.config = {"dim": dim, "state_dim": state_dim, "action_dim": action_dim, "hidden": hidden, "dropout": dropout}
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))
        self.project = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Dropout(dropout))
        self.state = nn.Sequential(nn.Linear(state_dim, hidden), nn.ReLU(), nn.Dropout(dropout))
        self.mlp = nn.Sequential(nn.Linear((FRAMES + 1) * hidden, hidden), nn.ReLU(), nn.Dropout(dropout),
                                 nn.Linear(hidden, action_dim))

    def forward(self, frames: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """frames: (B, FRAMES, dim) raw embeddings; state: (B, state_dim) state features."""
        z = self.project((frames - self.mean) / self.std).flatten(1)
        return self.mlp(torch.cat([z, self.state(state)], dim=1))


class HybridFusionNet(SavedModule):
    def __init__(self, *, dim: int, state_dim: int, action_dim: int, channels: int, kernel_size: int, projection: int):
        super().__init__()
        self.config = {"dim": dim, "state_dim": state_dim, "action_dim": action_dim, "channels": channels,
                       "kernel_size": kernel_size, "projection": projection}
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))
        pad = kernel_size // 2
        self.conv = nn.Sequential(
            nn.Conv1d(2, channels, kernel_size, padding=pad), nn.ReLU(),
            nn.Conv1d(channels, channels, kernel_size, padding=pad), nn.ReLU(),
        )
        self.image_projection = nn.Linear(dim, projection)
        self.state_projection = nn.Linear(state_dim, projection)
        self.out = nn.Linear(channels * action_dim + 2 * projection, action_dim)

    def forward(self, preds: torch.Tensor, frame: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """preds: (B, 2, A) the two models' predictions; frame: (B, dim) frame t's raw embedding;
        state: (B, state_dim) state features."""
        parts = [self.conv(preds).flatten(1), self.image_projection((frame - self.mean) / self.std),
                 self.state_projection(state)]
        return self.out(torch.cat(parts, dim=1))


class EarlyFusionModel:
    """Fit/predict over window rows, from the frame embeddings of a FrameStore (read part by
    part, as the image head does) and the state features."""

    def __init__(self, store, state_features: np.ndarray, windows: Windows, hp, buffer_parts: int):
        self.store = store
        self.state = torch.from_numpy(np.asarray(state_features, dtype=np.float32))
        self.rows = windows.frame_rows
        self.target = torch.from_numpy(np.array(windows.target))
        self.hp = hp
        self.order = buffered_order(store.part_of(self.rows[:, -1]), buffer_parts)

    def _forward(self, model: EarlyFusionNet, idx: np.ndarray) -> torch.Tensor:
        z = project_frames(model.project, model.mean, model.std, self.store, self.rows[idx])
        return model.mlp(torch.cat([z, model.state(self.state[torch.from_numpy(np.asarray(idx))])], dim=1))

    def fit(self, train_rows, val_rows, seed) -> Fitted:
        torch.manual_seed(seed)
        model = EarlyFusionNet(dim=self.store.dim, state_dim=self.state.shape[1], action_dim=self.target.shape[1],
                               hidden=self.hp.hidden, dropout=self.hp.dropout)
        mean, std = robust_standardiser(self.store, np.unique(self.rows[train_rows]))
        model.mean.copy_(mean)
        model.std.copy_(std)
        return fit(model, self._forward, self.target, train_rows, val_rows, hp=self.hp, seed=seed, order=self.order)

    def predict(self, fitted: Fitted, rows):
        return predict(fitted.model, self._forward, rows)


class HybridFusionModel:
    """Fit/predict over window rows: the two models' (out-of-fold) predictions, frame t's
    embedding (from a FrameStore, part by part) and the state features."""

    def __init__(self, image_pred, state_pred, store, state_features, windows: Windows, hp, buffer_parts: int):
        self.preds = torch.from_numpy(stack_inputs(image_pred, state_pred))
        self.store = store
        self.last = windows.frame_rows[:, -1]
        self.state = torch.from_numpy(np.asarray(state_features, dtype=np.float32))
        self.target = torch.from_numpy(np.array(windows.target))
        self.hp = hp
        self.order = buffered_order(store.part_of(self.last), buffer_parts)

    def _forward(self, model: HybridFusionNet, idx):
        i = torch.from_numpy(np.asarray(idx))
        frame = torch.from_numpy(self.store.take(self.last[idx])).float()
        return model(self.preds[i], frame, self.state[i])

    def fit(self, train_rows, val_rows, seed) -> Fitted:
        torch.manual_seed(seed)
        model = HybridFusionNet(dim=self.store.dim, state_dim=self.state.shape[1], action_dim=self.target.shape[1],
                                channels=self.hp.channels, kernel_size=self.hp.kernel_size, projection=self.hp.projection)
        mean, std = robust_standardiser(self.store, self.last[train_rows])
        model.mean.copy_(mean)
        model.std.copy_(std)
        return fit(model, self._forward, self.target, train_rows, val_rows, hp=self.hp, seed=seed, order=self.order)

    def predict(self, fitted: Fitted, rows):
        return predict(fitted.model, self._forward, rows)
