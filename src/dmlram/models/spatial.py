"""The spatial variant of the image model: a frozen backbone's mid-level maps (dmlram.features.maps),
read through a learned 1x1 convolution into keypoints by a spatial softmax, as visuomotor
policies do (robomimic, Diffusion Policy), instead of one pooled embedding per frame.

Per frame t-2..t: the map standardised per channel (train frames' statistics), a 1x1
convolution to `keypoints` channels, where the instruction is read (`spatial_language`) FiLM
(a per-keypoint scale and shift from its embedding, before the ReLU, so the instruction can
silence a keypoint's response where the other object is: language on the spatial map, as
CLIPort and RT-1 apply it), a ReLU and the spatial softmax (each keypoint's expected x, y).
The frames' keypoints, an MLP of the state features (the other models' `state_features`) and,
with language, an MLP of the instruction's embedding go to the head. The backbone stays frozen.
Fitted once per replicate on the train episodes with the project's protocol (`training.fit`);
nothing stacks on it, so it is not cross-fitted.

Gaps: no random-shift augmentation of the maps (a one-cell shift is 8 pixels); the maps of a
dataset are held in memory (the sims: ~60 MB for EfficientNet-Lite2's), not read part by part as
the pooled features are.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from dmlram.data.windows import FRAMES
from dmlram.models.end_to_end import FramesModel, FramesPolicy, SpatialSoftmax
from dmlram.models.training import SavedModule


def dataset_maps(raw_dir, embedder) -> np.ndarray:
    """(frames, C, H, W) maps of every frame of a raw folder, by global row (the windows'
    frame_rows), a part at a time."""
    from dmlram.core.readers import read_table
    from dmlram.data.contract import decode_image, part_paths, read_meta

    meta = read_meta(raw_dir)
    chunks = [embedder.maps([decode_image(b) for b in read_table(path, "the fetch stage", columns=["image"])["image"].to_pylist()])
              for path in part_paths(raw_dir, meta)]
    maps = np.concatenate(chunks)
    if len(maps) != meta["steps"]:
        raise ValueError(f"{raw_dir}: {len(maps)} frames read, its index says {meta['steps']}")
    return maps


class SpatialNet(SavedModule):
    def __init__(self, *, channels: int, keypoints: int, state_dim: int, action_dim: int, hidden: int,
                 dropout: float, text_dim: int = 0):
        super().__init__()
        self.config = {"channels": channels, "keypoints": keypoints, "state_dim": state_dim, "action_dim": action_dim,
                       "hidden": hidden, "dropout": dropout, "text_dim": text_dim}
        self.register_buffer("map_mean", torch.zeros(channels))
        self.register_buffer("map_std", torch.ones(channels))
        self.points = nn.Conv2d(channels, keypoints, 1)
        self.film = nn.Linear(text_dim, 2 * keypoints) if text_dim else None
        self.keypoints = SpatialSoftmax()
        self.state = nn.Sequential(nn.Linear(state_dim, hidden), nn.ReLU())
        self.text = nn.Sequential(nn.Linear(text_dim, hidden), nn.ReLU()) if text_dim else None
        self.head = nn.Sequential(nn.Linear(FRAMES * 2 * keypoints + hidden * (2 if text_dim else 1), hidden), nn.ReLU(),
                                  nn.Dropout(dropout), nn.Linear(hidden, action_dim))

    def keypoints_of(self, maps: torch.Tensor, text: torch.Tensor | None = None) -> torch.Tensor:
        """(B, FRAMES * 2K): each frame's keypoints; maps (B, FRAMES, C, H, W)."""
        b, f = maps.shape[:2]
        x = (maps.flatten(0, 1).float() - self.map_mean[:, None, None]) / self.map_std[:, None, None]
        x = self.points(x)
        if self.film is not None:
            scale, shift = self.film(text).repeat_interleave(f, dim=0).chunk(2, dim=1)
            x = x * (1 + scale[:, :, None, None]) + shift[:, :, None, None]
        return self.keypoints(torch.relu(x)).view(b, -1)

    def forward(self, maps: torch.Tensor, state: torch.Tensor, text: torch.Tensor | None = None) -> torch.Tensor:
        parts = [self.keypoints_of(maps, text), self.state(state)] + ([self.text(text)] if self.film is not None else [])
        return self.head(torch.cat(parts, dim=1))


class Maps:
    """Every frame's map of a dataset by global row (`dataset_maps`); `take` gives each window's
    frames' maps (B, FRAMES, C, H, W), as FramesModel reads its frames."""

    def __init__(self, maps: np.ndarray):
        self.maps = maps

    def take(self, frame_rows: np.ndarray) -> np.ndarray:
        return self.maps[frame_rows]


class SpatialModel(FramesModel):
    """The spatial variant's fits (`FramesModel`: window rows, state features, the instruction):
    the maps from `Maps`, standardised per channel with the train frames' statistics."""

    def build(self) -> SpatialNet:
        return SpatialNet(channels=self.frames.maps.shape[1], keypoints=self.hp.keypoints, hidden=self.hp.hidden,
                          dropout=self.hp.dropout, **self.dims())

    def prepare(self, model: SpatialNet, train_rows: np.ndarray) -> None:
        x = self.frames.maps[np.unique(self.windows.frame_rows[train_rows])].astype(np.float32)
        model.map_mean.copy_(torch.from_numpy(x.mean(axis=(0, 2, 3))))
        model.map_std.copy_(torch.from_numpy(np.maximum(x.std(axis=(0, 2, 3)), 1e-3)))


class SpatialPolicy(FramesPolicy):
    """The saved spatial model as a policy batched over episodes (`FramesPolicy`). Its
    `embedder` (a MapEmbedder) computes the maps: the rollouts' `Together` computes them once per
    step for every policy sharing it and passes them in as `embedded`."""

    def __init__(self, model: SpatialNet, norm: dict, embedder, encoder=None):
        super().__init__(model, norm, encoder)
        self.embedder = embedder

    @classmethod
    def from_files(cls, model_path, norm: dict, language_dir=None, embedder=None) -> SpatialPolicy:
        """The saved model with the map embedder its info describes (or `embedder`, shared)."""
        from dmlram.features.maps import MapEmbedder
        from dmlram.models.end_to_end import text_embedder

        model, info = SpatialNet.load(model_path)
        embedder = embedder or MapEmbedder.from_description(info["maps"])
        encoder = text_embedder(info["text_encoder"], language_dir) if model.config.get("text_dim") else None
        return cls(model, norm, embedder, encoder)

    def inputs(self, images, embedded=None) -> np.ndarray:
        return self.embedder.maps(images) if embedded is None else embedded

    @staticmethod
    def stack(frames: list) -> np.ndarray:
        return np.stack(frames)
