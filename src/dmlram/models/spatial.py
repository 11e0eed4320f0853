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

from collections import deque

import numpy as np
import torch
from torch import nn

from dmlram.data.windows import FRAMES, push_history, state_features
from dmlram.models.end_to_end import SpatialSoftmax
from dmlram.models.training import Fitted, SavedModule, fit, predict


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


class SpatialModel:
    """Fit/predict over window rows like the other models: frame rows, states and targets from
    the windows in memory, maps by frame row (`dataset_maps`)."""

    def __init__(self, maps: np.ndarray, windows, hp, instruction=None):
        self.maps, self.windows, self.hp, self.instruction = maps, windows, hp, instruction
        self.history = windows.norm["state_history"]

    def _take(self, rows: np.ndarray) -> dict:
        w = self.windows
        batch = {"maps": self.maps[w.frame_rows[rows]], "state": state_features(w.state[rows], self.history),
                 "target": w.target[rows]}
        if self.instruction is not None:
            batch["text"] = self.instruction.take(rows)
        return batch

    @staticmethod
    def _forward(model: SpatialNet, batch: dict) -> torch.Tensor:
        text = torch.from_numpy(batch["text"]) if "text" in batch else None
        return model(torch.from_numpy(batch["maps"]), torch.from_numpy(batch["state"]), text)

    def fit(self, train_rows: np.ndarray, val_rows: np.ndarray, seed: int) -> Fitted:
        torch.manual_seed(seed)
        model = SpatialNet(channels=self.maps.shape[1], keypoints=self.hp.keypoints,
                           state_dim=state_features(self.windows.state[:1], self.history).shape[1],
                           action_dim=self.windows.target.shape[1], hidden=self.hp.hidden, dropout=self.hp.dropout,
                           text_dim=0 if self.instruction is None else self.instruction.dim)
        frames = np.unique(self.windows.frame_rows[train_rows])  # the train frames' channel statistics
        x = self.maps[frames].astype(np.float32)
        model.map_mean.copy_(torch.from_numpy(x.mean(axis=(0, 2, 3))))
        model.map_std.copy_(torch.from_numpy(np.maximum(x.std(axis=(0, 2, 3)), 1e-3)))
        return fit(model, self._forward, self._take, train_rows, val_rows, hp=self.hp, seed=seed)

    def predict(self, fitted: Fitted, rows: np.ndarray) -> np.ndarray:
        return predict(fitted.model, self._forward, self._take, rows)


class SpatialPolicy:
    """The saved spatial model as a policy batched over episodes (as `EndToEndPolicy`): per
    episode the last FRAMES maps and `state_history` standardised states, an episode's first
    observation repeated as its history. `embedder` (a MapEmbedder) computes the maps: the
    rollouts' `Together` computes them once per step for every policy sharing it, and passes them
    in as `embedded`."""

    needs_images = True

    def __init__(self, model: SpatialNet, norm: dict, embedder, encoder=None):
        self.model, self.norm, self.embedder, self.encoder = model.eval(), norm, embedder, encoder
        self.history = norm["state_history"]
        self.s_mean, self.s_std = np.asarray(norm["state_mean"]), np.asarray(norm["state_std"])
        self.reset()

    @classmethod
    def from_files(cls, model_path, norm: dict, language_dir=None, embedder=None) -> SpatialPolicy:
        """The saved model with the map embedder its info describes (or `embedder`, shared)."""
        from dmlram.features.maps import MapEmbedder
        from dmlram.models.end_to_end import text_embedder

        model, info = SpatialNet.load(model_path)
        embedder = embedder or MapEmbedder.from_description(info["maps"])
        encoder = text_embedder(info["text_encoder"], language_dir) if model.config.get("text_dim") else None
        return cls(model, norm, embedder, encoder)

    def instruct(self, instructions: list[str]) -> None:
        if self.encoder is not None:
            self.text = self.encoder.embed(instructions)

    def reset(self, episodes: int = 1) -> None:
        self.frames = [deque(maxlen=FRAMES) for _ in range(episodes)]
        self.states = [deque(maxlen=self.history) for _ in range(episodes)]
        self.text = None

    def select_action(self, images, states, episodes: list[int] | None = None, embedded=None) -> np.ndarray:
        """(N, A) raw actions (float32) for N episodes' new frames (or their maps, `embedded`)
        and raw states."""
        from dmlram.data.windows import raw_actions

        which = list(range(len(states))) if episodes is None else list(episodes)
        maps = self.embedder.maps(images) if embedded is None else embedded
        for m, state, i in zip(maps, states, which):
            push_history(self.frames[i], m)
            push_history(self.states[i], (np.asarray(state, np.float64) - self.s_mean) / self.s_std)
        x = np.stack([np.stack(list(self.frames[i])) for i in which])
        window = np.stack([np.concatenate(list(self.states[i])) for i in which]).astype(np.float32)
        text = None
        if self.encoder is not None:
            if self.text is None:
                raise ValueError("a language-conditioned policy needs each episode's instruction first (instruct)")
            text = torch.from_numpy(self.text[which])
        with torch.inference_mode():
            z = self.model(torch.from_numpy(x), torch.from_numpy(state_features(window, self.history)), text).numpy()
        return raw_actions(z, self.norm).astype(np.float32)
