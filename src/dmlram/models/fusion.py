"""Model 3: fusion of the two modalities. Three strategies (params `fusion.compare`; each one
`FusionStrategy` class, registered in `STRATEGIES`):

- `late` (the paper's): a small 1-D CNN reads the image and state models' predictions as 2
  channels over the action dimensions and outputs the final (standardised) action.
- `early`: one network over both modalities' inputs, no per-modality model in between: the
  embeddings of frames t-2, t-1, t (standardised, each projected by one shared linear layer, as
  in the image head) and the state model's input features (the standardised state window and its
  step-to-step differences, projected by another), concatenated, then an MLP.
- `stack_state`: the control for "is the gain multimodal, or only stacking?": the late CNN and
  its training exactly as the headline's, with the image input removed (its channel held at 0),
  so that it stacks the state model's prediction alone. Headline minus stack_state is what the
  image modality adds beyond a learned re-weighting of the state model.
- `hybrid`: the late CNN over the two predictions, whose output layer also sees a
  low-dimensional (`fusion.projection`) linear projection of frame t's embedding and of the state
  features: the predictions carry each modality's verdict, the projections what they left out.

- `late_language` and `early_language`: late and early fusion with the instruction as a third
  input (its embedding by the frozen sentence encoder `language.encoder`, projected), each fitted
  with the pre-trained encoder's embeddings and with its random-weight twin's; "with minus
  without language" is each against late and early. A dataset whose instructions tell nothing
  apart has them skipped.

Whatever reads the other models' predictions (late, hybrid) is fitted on their out-of-fold
predictions only (`crossfit` made them), so it never learns from a prediction made on a row the
producing model had been fitted on. All are trained with the same protocol: crossfit by episode
fold (out-of-fold on train, refit on all train for val and test), early stopping on val.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from dmlram.core import layout
from dmlram.core.params import FUSION_STRATEGIES, LANGUAGE_STRATEGIES
from dmlram.data.parts import buffered_order
from dmlram.data.windows import FRAMES, last_frames, state_features
from dmlram.models.training import Fitted, SavedModule, fit, fit_on_frames, predict, project_windows, robust_standardiser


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


class FusionStrategy:
    """What every fusion strategy declares, so that a stage can build any of them by name
    (`STRATEGIES`): `needs`, the inputs its constructor takes (of "image_pred", "state_pred",
    "target", "frames", "windows"; plus the fusion params and buffer_parts), and `inputs`, what
    its outputs record as read. A strategy is then fitted and predicts like any crossfit model."""

    name: str
    needs: tuple[str, ...]
    uses_regressor: bool  # reads the state regressor's predictions (its model id names the pair)

    @classmethod
    def build(cls, available: dict, hp, buffer_parts: int):
        missing = [n for n in cls.needs if available.get(n) is None]
        if missing:
            raise ValueError(f"fusion strategy {cls.name!r} needs {missing}")
        args = [available[n] for n in cls.needs]
        return cls(*args, hp) if "frames" not in cls.needs else cls(*args, hp, buffer_parts)

    @staticmethod
    def inputs(backbone: str, regressor: str) -> list[str]:
        raise NotImplementedError


class FusionModel(FusionStrategy):
    """The late CNN over the two models' predictions: it holds them and the targets (like the
    predictions files, a few floats per row), nothing of the windows or the features."""

    name, needs, uses_regressor = "late", ("image_pred", "state_pred", "target"), True

    @staticmethod
    def inputs(backbone: str, regressor: str) -> list[str]:
        return [layout.image_model(backbone), layout.state_model(regressor)]

    def __init__(self, image_pred: np.ndarray, state_pred: np.ndarray, target: np.ndarray, hp):
        self.x = stack_inputs(image_pred, state_pred)
        self.target = np.asarray(target, np.float32)
        self.hp = hp

    def _take(self, idx) -> dict:
        return {"x": self.x[idx], "target": self.target[idx]}

    @staticmethod
    def _forward(model, batch):
        return model(torch.from_numpy(batch["x"]))

    def fit(self, train_rows, val_rows, seed) -> Fitted:
        torch.manual_seed(seed)
        model = FusionCNN(action_dim=self.target.shape[1], channels=self.hp.channels, kernel_size=self.hp.kernel_size)
        return fit(model, self._forward, self._take, train_rows, val_rows, hp=self.hp, seed=seed)

    def predict(self, fitted: Fitted, rows):
        return predict(fitted.model, self._forward, self._take, rows)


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

    def project_frames(self, embeddings: torch.Tensor) -> torch.Tensor:
        """(..., dim) raw embeddings -> (..., hidden), as the image head's."""
        return self.project((embeddings - self.mean) / self.std)

    def from_projections(self, z: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """(B, FRAMES, hidden) projected frames and (B, state_dim) state features -> (B, A)."""
        return self.mlp(torch.cat([z.flatten(1), self.state(state)], dim=1))

    def forward(self, frames: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """frames: (B, FRAMES, dim) raw embeddings; state: (B, state_dim) state features.
        Training runs the same two steps (each distinct frame of a batch projected once)."""
        return self.from_projections(self.project_frames(frames), state)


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


def state_dim(windows) -> int:
    """Width of the state features (windows.state_features) of a window store's rows."""
    return state_features(windows.take(np.zeros(1, np.int64))["state"], windows.norm["state_history"]).shape[1]


class EarlyFusionModel(FusionStrategy):
    """Fit/predict over window rows, a batch at a time: frame rows, states and targets from a
    window store, the frame embeddings from a FrameStore (read part by part, as the image head
    does)."""

    name, needs, uses_regressor = "early", ("frames", "windows"), False

    @staticmethod
    def inputs(backbone: str, regressor: str) -> list[str]:
        return [f"features {backbone}", "state window"]

    def __init__(self, frames, windows, hp, buffer_parts: int):
        self.frames = frames
        self.windows = windows
        self.history = windows.norm["state_history"]
        self.hp = hp
        self.order = buffered_order(frames.part_of(last_frames(windows)), buffer_parts)

    def _forward(self, model: EarlyFusionNet, batch: dict) -> torch.Tensor:
        z = project_windows(model, self.frames, batch["frame_rows"])
        return model.from_projections(z, torch.from_numpy(state_features(batch["state"], self.history)))

    def fit(self, train_rows, val_rows, seed) -> Fitted:
        def build():
            return EarlyFusionNet(dim=self.frames.dim, state_dim=state_dim(self.windows),
                                  action_dim=len(self.windows.norm["action_mean"]), hidden=self.hp.hidden,
                                  dropout=self.hp.dropout)

        return fit_on_frames(build, self.frames, self.windows, self._forward, train_rows, val_rows, hp=self.hp, seed=seed,
                             order=self.order)

    def predict(self, fitted: Fitted, rows):
        return predict(fitted.model, self._forward, self.windows.take, rows)


class HybridFusionModel(FusionStrategy):
    """Fit/predict over window rows: the two models' (out-of-fold) predictions (held, a few
    floats per row), and a batch at a time frame t's embedding (FrameStore) and the state
    features and targets (window store)."""

    name, needs, uses_regressor = "hybrid", ("image_pred", "state_pred", "frames", "windows"), True

    @staticmethod
    def inputs(backbone: str, regressor: str) -> list[str]:
        return [layout.image_model(backbone), layout.state_model(regressor), f"features {backbone}", "state window"]

    def __init__(self, image_pred, state_pred, frames, windows, hp, buffer_parts: int):
        self.preds = stack_inputs(image_pred, state_pred)
        self.frames = frames
        self.windows = windows
        self.history = windows.norm["state_history"]
        self.hp = hp
        self.order = buffered_order(frames.part_of(last_frames(windows)), buffer_parts)

    def _take(self, idx) -> dict:
        return {**self.windows.take(idx), "preds": self.preds[idx]}

    def _forward(self, model: HybridFusionNet, batch: dict):
        frame = torch.from_numpy(self.frames.take(batch["frame_rows"][:, -1])).float()
        state = torch.from_numpy(state_features(batch["state"], self.history))
        return model(torch.from_numpy(batch["preds"]), frame, state)

    def fit(self, train_rows, val_rows, seed) -> Fitted:
        torch.manual_seed(seed)
        model = HybridFusionNet(dim=self.frames.dim, state_dim=state_dim(self.windows),
                                action_dim=len(self.windows.norm["action_mean"]), channels=self.hp.channels,
                                kernel_size=self.hp.kernel_size, projection=self.hp.projection)
        mean, std = robust_standardiser(self.frames, self.windows, train_rows, last_only=True)
        model.mean.copy_(mean)
        model.std.copy_(std)
        return fit(model, self._forward, self._take, train_rows, val_rows, hp=self.hp, seed=seed, order=self.order)

    def predict(self, fitted: Fitted, rows):
        return predict(fitted.model, self._forward, self._take, rows)


# every strategy by its params name (`fusion.compare`); params.py spells the allowed names without
# importing torch, so the two are checked against each other here
class StateStackModel(FusionModel):
    """The late CNN over the state model's prediction alone (the image channel held at 0)."""

    name, needs, uses_regressor = "stack_state", ("state_pred", "target"), True

    @staticmethod
    def inputs(backbone: str, regressor: str) -> list[str]:
        return [layout.state_model(regressor)]

    def __init__(self, state_pred: np.ndarray, target: np.ndarray, hp):
        super().__init__(np.zeros_like(state_pred), state_pred, target, hp)


class LateLanguageNet(SavedModule):
    """The late CNN over the two models' predictions whose output layer also reads the
    instruction's embedding, projected to `projection` (the instruction as a third input)."""

    def __init__(self, *, action_dim: int, channels: int, kernel_size: int, text_dim: int, projection: int):
        super().__init__()
        self.config = {"action_dim": action_dim, "channels": channels, "kernel_size": kernel_size,
                       "text_dim": text_dim, "projection": projection}
        pad = kernel_size // 2
        self.conv = nn.Sequential(
            nn.Conv1d(2, channels, kernel_size, padding=pad), nn.ReLU(),
            nn.Conv1d(channels, channels, kernel_size, padding=pad), nn.ReLU(),
        )
        self.text = nn.Sequential(nn.Linear(text_dim, projection), nn.ReLU())
        self.out = nn.Linear(channels * action_dim + projection, action_dim)

    def forward(self, preds: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        """preds: (B, 2, A) as FusionCNN's; text: (B, text_dim) the instruction's embedding."""
        return self.out(torch.cat([self.conv(preds).flatten(1), self.text(text)], dim=1))


class LateLanguageModel(FusionStrategy):
    """`late_language`: the late fusion with the instruction as a third input, fitted as late is."""

    name, needs, uses_regressor = "late_language", ("image_pred", "state_pred", "target", "instruction"), True

    @staticmethod
    def inputs(backbone: str, regressor: str) -> list[str]:
        return [layout.image_model(backbone), layout.state_model(regressor), "instruction"]

    def __init__(self, image_pred, state_pred, target, instruction, hp):
        self.x = stack_inputs(image_pred, state_pred)
        self.target = np.asarray(target, np.float32)
        self.instruction, self.hp = instruction, hp

    def _take(self, idx) -> dict:
        return {"x": self.x[idx], "text": self.instruction.take(idx), "target": self.target[idx]}

    @staticmethod
    def _forward(model, batch):
        return model(torch.from_numpy(batch["x"]), torch.from_numpy(batch["text"]))

    def fit(self, train_rows, val_rows, seed) -> Fitted:
        torch.manual_seed(seed)
        model = LateLanguageNet(action_dim=self.target.shape[1], channels=self.hp.channels, kernel_size=self.hp.kernel_size,
                                text_dim=self.instruction.dim, projection=self.hp.projection)
        return fit(model, self._forward, self._take, train_rows, val_rows, hp=self.hp, seed=seed)

    def predict(self, fitted: Fitted, rows):
        return predict(fitted.model, self._forward, self._take, rows)


class EarlyLanguageNet(EarlyFusionNet):
    """Early fusion with a third input: the instruction's embedding, projected like the state, so
    that the MLP can condition what it reads of the frames and the state on the instruction."""

    def __init__(self, *, dim: int, state_dim: int, action_dim: int, hidden: int, dropout: float, text_dim: int):
        super().__init__(dim=dim, state_dim=state_dim, action_dim=action_dim, hidden=hidden, dropout=dropout)
        self.config["text_dim"] = text_dim
        self.text = nn.Sequential(nn.Linear(text_dim, hidden), nn.ReLU(), nn.Dropout(dropout))
        self.mlp = nn.Sequential(nn.Linear((FRAMES + 2) * hidden, hidden), nn.ReLU(), nn.Dropout(dropout),
                                 nn.Linear(hidden, action_dim))

    def from_projections(self, z: torch.Tensor, state: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([z.flatten(1), self.state(state), self.text(text)], dim=1))

    def forward(self, frames: torch.Tensor, state: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        return self.from_projections(self.project_frames(frames), state, text)


class EarlyLanguageModel(EarlyFusionModel):
    """`early_language`: early fusion over the frames, the state window and the instruction."""

    name, needs, uses_regressor = "early_language", ("frames", "windows", "instruction"), False

    @staticmethod
    def inputs(backbone: str, regressor: str) -> list[str]:
        return [f"features {backbone}", "state window", "instruction"]

    def __init__(self, frames, windows, instruction, hp, buffer_parts: int):
        super().__init__(frames, windows, hp, buffer_parts)
        self.instruction = instruction

    def _take(self, idx) -> dict:
        return {**self.windows.take(idx), "text": self.instruction.take(idx)}

    def _forward(self, model: EarlyLanguageNet, batch: dict) -> torch.Tensor:
        z = project_windows(model, self.frames, batch["frame_rows"])
        return model.from_projections(z, torch.from_numpy(state_features(batch["state"], self.history)),
                                      torch.from_numpy(batch["text"]))

    def fit(self, train_rows, val_rows, seed) -> Fitted:
        torch.manual_seed(seed)
        model = EarlyLanguageNet(dim=self.frames.dim, state_dim=state_dim(self.windows),
                                 action_dim=len(self.windows.norm["action_mean"]), hidden=self.hp.hidden,
                                 dropout=self.hp.dropout, text_dim=self.instruction.dim)
        mean, std = robust_standardiser(self.frames, self.windows, train_rows)
        model.mean.copy_(mean)
        model.std.copy_(std)
        return fit(model, self._forward, self._take, train_rows, val_rows, hp=self.hp, seed=seed, order=self.order)

    def predict(self, fitted: Fitted, rows):
        return predict(fitted.model, self._forward, self._take, rows)


STRATEGIES: dict[str, type[FusionStrategy]] = {c.name: c for c in (FusionModel, EarlyFusionModel, HybridFusionModel,
                                                                    StateStackModel, LateLanguageModel,
                                                                    EarlyLanguageModel)}
if tuple(n for n, c in STRATEGIES.items() if "instruction" in c.needs) != LANGUAGE_STRATEGIES:
    raise ImportError(f"the strategies reading the instruction are not params LANGUAGE_STRATEGIES {LANGUAGE_STRATEGIES}")
if tuple(STRATEGIES) != FUSION_STRATEGIES:
    raise ImportError(f"dmlram.models.fusion.STRATEGIES {tuple(STRATEGIES)} != params FUSION_STRATEGIES {FUSION_STRATEGIES}")
