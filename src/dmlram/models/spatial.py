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

While training, each map may be moved by up to `spatial.shift` cells at random (random shift;
a cell is 8 pixels of the 128 px frame). Gap: the maps of a dataset are held in memory (the
sims: ~60 MB for EfficientNet-Lite2's), not read part by part as the pooled features are.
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
    frame_rows): the parts in forked workers of one thread each, one per core (`parallel_map`, as
    featurize embeds them), in row order."""
    from dmlram.core.parallel import parallel_map
    from dmlram.core.readers import read_table
    from dmlram.data.contract import decode_image, part_paths, read_meta

    def part_maps(path) -> np.ndarray:
        return embedder.maps([decode_image(b) for b in read_table(path, "the fetch stage", columns=["image"])["image"].to_pylist()])

    meta = read_meta(raw_dir)
    maps = np.concatenate(parallel_map(part_maps, part_paths(raw_dir, meta)))
    if len(maps) != meta["steps"]:
        raise ValueError(f"{raw_dir}: {len(maps)} frames read, its index says {meta['steps']}")
    return maps


class SpatialNet(SavedModule):
    def __init__(self, *, channels: int, map_hw: tuple[int, int], keypoints: int, state_dim: int, action_dim: int,
                 hidden: int, dropout: float, text_dim: int = 0, shift: int = 0):
        super().__init__()
        self.config = {"channels": channels, "map_hw": [int(map_hw[0]), int(map_hw[1])], "keypoints": keypoints,
                       "state_dim": state_dim, "action_dim": action_dim, "hidden": hidden, "dropout": dropout,
                       "text_dim": text_dim, "shift": shift}
        self.shift = shift  # the random-shift augmentation, in training mode only (like dropout)
        self.register_buffer("map_mean", torch.zeros(channels))
        self.register_buffer("map_std", torch.ones(channels))
        self.points = nn.Conv2d(channels, keypoints, 1)
        self.keypoints = SpatialSoftmax(map_hw)
        self.film = nn.Linear(text_dim, 2 * keypoints) if text_dim else None
        self.state = nn.Sequential(nn.Linear(state_dim, hidden), nn.ReLU())
        self.text = nn.Sequential(nn.Linear(text_dim, hidden), nn.ReLU()) if text_dim else None
        self.head = nn.Sequential(nn.Linear(FRAMES * 2 * keypoints + hidden * (2 if text_dim else 1), hidden), nn.ReLU(),
                                  nn.Dropout(dropout), nn.Linear(hidden, action_dim))

    def standardise(self, maps: torch.Tensor) -> torch.Tensor:
        """(N, C, H, W) maps -> (N, H*W, C) float32, each channel standardised, channels last: the
        1x1 convolution is then one matrix product over every cell."""
        x = maps.float().flatten(2).transpose(1, 2)
        return (x - self.map_mean) / self.map_std

    def cell_keypoints(self, x: torch.Tensor, text: torch.Tensor | None = None) -> torch.Tensor:
        """(N, 2K) keypoints of N standardised maps (N, H*W, C) and, with language, each map's
        instruction embedding (N, D): the 1x1 convolution's weights as a matrix, FiLM per
        keypoint, the ReLU and the spatial softmax (each keypoint's expected x, then y)."""
        z = self.points.weight.flatten(1) @ x.transpose(1, 2) + self.points.bias[:, None]  # (N, K, H*W)
        if self.film is not None:
            scale, shift = self.film(text).chunk(2, dim=1)
            z = z * (1 + scale[:, :, None]) + shift[:, :, None]
        return self.keypoints.flat(torch.relu(z))

    def head_of(self, keypoints: torch.Tensor, state: torch.Tensor, text: torch.Tensor | None) -> torch.Tensor:
        parts = [keypoints, self.state(state)] + ([self.text(text)] if self.film is not None else [])
        return self.head(torch.cat(parts, dim=1))

    def forward(self, maps: torch.Tensor, state: torch.Tensor, text: torch.Tensor | None = None) -> torch.Tensor:
        """maps (B, FRAMES, C, H, W) as MapEmbedder gives them (the closed loop)."""
        b, f = maps.shape[:2]
        frame_text = text.repeat_interleave(f, dim=0) if self.film is not None else None
        keypoints = self.cell_keypoints(self.standardise(maps.flatten(0, 1)), frame_text).view(b, -1)
        return self.head_of(keypoints, state, text)

    def forward_unique(self, x: torch.Tensor, inverse: torch.Tensor, state: torch.Tensor,
                       text: torch.Tensor | None = None, frame_text: torch.Tensor | None = None) -> torch.Tensor:
        """What `forward` computes, from a batch's distinct frames (training: windows share
        frames): x (U, H*W, C) standardised, `inverse` (B, FRAMES) each window's frames' places in
        x, `frame_text` (U, D) each distinct frame's instruction (an episode's frames share one)."""
        if self.training and self.shift:
            x = self.shifted(x)
        keypoints = self.cell_keypoints(x, frame_text)[inverse].flatten(1)
        return self.head_of(keypoints, state, text)

    def shifted(self, x: torch.Tensor) -> torch.Tensor:
        """Each standardised map (U, H*W, C) moved by up to `shift` cells each way at random, its
        edge cells repeated (random shift, as robomimic and Diffusion Policy crop their frames):
        one gather of each cell's source, the padding as clamped indices."""
        (h, w), s = self.map_hw, self.shift
        dy, dx = torch.randint(0, 2 * s + 1, (2, len(x), 1)) - s
        rows = (torch.arange(h) + dy).clamp(0, h - 1)  # (U, H)
        cols = (torch.arange(w) + dx).clamp(0, w - 1)  # (U, W)
        source = (rows[:, :, None] * w + cols[:, None, :]).flatten(1)  # (U, H*W)
        return x[torch.arange(len(x))[:, None], source]

    @property
    def map_hw(self) -> tuple[int, int]:
        return self.config["map_hw"]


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
        return SpatialNet(channels=self.frames.maps.shape[1], map_hw=self.frames.maps.shape[2:], keypoints=self.hp.keypoints,
                          hidden=self.hp.hidden, dropout=self.hp.dropout, shift=self.hp.shift, **self.dims())

    def prepare(self, model: SpatialNet, train_rows: np.ndarray) -> None:
        x = self.frames.maps[np.unique(self.windows.frame_rows[train_rows])].astype(np.float32)
        model.map_mean.copy_(torch.from_numpy(x.mean(axis=(0, 2, 3))))
        model.map_std.copy_(torch.from_numpy(np.maximum(x.std(axis=(0, 2, 3)), 1e-3)))
        # every frame standardised once per fit, not once per window and epoch (~0.1 GB a sim)
        with torch.no_grad():
            self.standardised = model.standardise(torch.from_numpy(self.frames.maps)).contiguous()

    def frame_inputs(self, frame_rows: np.ndarray) -> dict:
        """The batch's distinct frames once each (a window shares two of its three frames with
        the next one), where each window's frames are among them, and the first window of each."""
        unique, first, inverse = np.unique(frame_rows, return_index=True, return_inverse=True)
        return {"maps": self.standardised[torch.from_numpy(unique)], "inverse": torch.from_numpy(inverse.reshape(frame_rows.shape)),
                "first_window": first // frame_rows.shape[1]}

    @staticmethod
    def _forward(model: SpatialNet, batch: dict) -> torch.Tensor:
        text = torch.from_numpy(batch["text"]) if "text" in batch else None
        frame_text = text[torch.from_numpy(batch["first_window"])] if text is not None else None
        return model.forward_unique(batch["maps"], batch["inverse"], torch.from_numpy(batch["state"]), text, frame_text)


class SpatialPolicy(FramesPolicy):
    """The saved spatial model as a policy batched over episodes (`FramesPolicy`). Its
    `embedder` (a MapEmbedder) computes the maps: the rollouts' `Together` computes them once per
    step for every policy sharing it and passes them in as `embedded`."""

    def __init__(self, model: SpatialNet, norm: dict, embedder, encoder=None, info: dict | None = None):
        """`info`: what the model's file says (`from_files`), None for a network not loaded from one."""
        super().__init__(model, norm, encoder)
        self.embedder, self.info = embedder, info

    @classmethod
    def from_files(cls, model_path, norm: dict, language_dir=None, embedder=None) -> SpatialPolicy:
        """The saved model with the map embedder its info describes (or `embedder`, shared)."""
        from dmlram.features.maps import MapEmbedder
        from dmlram.models.end_to_end import text_embedder

        model, info = SpatialNet.load(model_path)
        embedder = embedder or MapEmbedder.from_description(info["maps"])
        encoder = text_embedder(info["text_encoder"], language_dir) if model.config.get("text_dim") else None
        return cls(model, norm, embedder, encoder, info)

    def inputs(self, images, embedded=None) -> np.ndarray:
        return self.embedder.maps(images) if embedded is None else embedded

    @staticmethod
    def stack(frames: list) -> np.ndarray:
        return np.stack(frames)
