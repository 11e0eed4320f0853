"""The end-to-end baseline: a small policy trained from pixels, no frozen backbone (behaviour
cloning, as a robot-learning reader expects the frozen-feature late fusion measured against).

A CNN reads frames t-2, t-1, t stacked on the channel axis (3 x 3 channels at
`end_to_end.image_size`), ending in a spatial softmax (each feature map's expected x and y, the
keypoint layer of visuomotor policies since Levine et al. 2016), an MLP reads the state features
the other models read (`windows.state_features`: the standardised state window and its
differences), and one more MLP maps both to the standardised action. Trained with the project's
protocol (`training.fit`: seeded AdamW, early stopping on the validation episodes) on the train
episodes, with random-shift augmentation (each batch's frames padded and cropped back at a random
offset, as DrQ and Diffusion Policy do: with a few thousand frames a CNN from scratch overfits
without it). Nothing stacks on its predictions, so it is fitted once per replicate on all train
episodes, not cross-fitted. Where the instructions vary, a language-conditioned twin
(`end_to_end_language`: FiLM from the instruction's embedding) is fitted beside it.

`Pixels` holds every frame of a dataset at `image_size` as uint8 in memory (the sims: 2,400
frames, 12 KiB each at 64 px); a dataset whose frames outgrow memory would need it read part by
part, as the features are.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from dmlram.data.windows import FRAMES, push_history, state_features
from dmlram.models.training import Fitted, SavedModule, fit, predict


def resize_frames(rgbs, size: int) -> np.ndarray:
    """(N, 3, size, size) uint8 from HxWx3 uint8 frames (PIL's bilinear resize, antialiased):
    the one preprocessing of training and of the closed loop."""
    from PIL import Image

    out = np.empty((len(rgbs), 3, size, size), np.uint8)
    for i, rgb in enumerate(rgbs):
        img = Image.fromarray(np.asarray(rgb, np.uint8))
        if img.size != (size, size):
            img = img.resize((size, size), Image.BILINEAR)
        out[i] = np.asarray(img).transpose(2, 0, 1)
    return out


class Pixels:
    """Every frame of a raw folder at `size` px, uint8, by global row number (the windows'
    frame_rows), decoded once."""

    def __init__(self, raw_dir, size: int):
        import pyarrow.parquet as pq

        from dmlram.data.contract import decode_image, part_paths, read_meta

        meta = read_meta(raw_dir)
        chunks = []
        for path in part_paths(raw_dir, meta):
            images = pq.read_table(path, columns=["image"])["image"].to_pylist()
            chunks.append(resize_frames([decode_image(b) for b in images], size))
        self.frames = np.concatenate(chunks)
        if len(self.frames) != meta["steps"]:
            raise ValueError(f"{raw_dir}: {len(self.frames)} frames decoded, its index says {meta['steps']}")

    def take(self, frame_rows: np.ndarray) -> np.ndarray:
        """(B, FRAMES * 3, S, S) uint8: each window's frames stacked on the channel axis."""
        x = self.frames[frame_rows]  # (B, FRAMES, 3, S, S)
        return x.reshape(len(frame_rows), -1, *x.shape[-2:])


class SpatialSoftmax(nn.Module):
    """Feature maps -> keypoints: each map's softmax-weighted mean x and y in [-1, 1], every
    map's x, then every map's y ((B, 2C)). The one keypoint layer of the end-to-end net and of
    the spatial variant (`flat`: maps already flattened to (B, C, H*W), channels last upstream)."""

    def __init__(self, map_hw: tuple[int, int]):
        super().__init__()
        h, w = map_hw
        xs, ys = torch.linspace(-1, 1, w), torch.linspace(-1, 1, h)
        # each cell's (x, y), rows first: a buffer so it follows the module to a device, not saved
        self.register_buffer("cells", torch.stack([xs.repeat(h), ys.repeat_interleave(w)], dim=1), persistent=False)

    def flat(self, logits: torch.Tensor) -> torch.Tensor:
        points = torch.softmax(logits, dim=-1) @ self.cells  # (B, C, 2)
        return torch.cat([points[..., 0], points[..., 1]], dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, C, H, W)."""
        return self.flat(x.flatten(2))


def random_shift(x: torch.Tensor, pad: int) -> torch.Tensor:
    """Each image of (N, C, H, W) padded by `pad` (edge pixels repeated) and cropped back at a
    random offset (torch's generator: seeded by `training.fit`)."""
    n, c, h, w = x.shape
    padded = nn.functional.pad(x, (pad,) * 4, mode="replicate")
    dy, dx = torch.randint(0, 2 * pad + 1, (2, n))
    rows = (dy[:, None] + torch.arange(h))[:, None, :, None]
    cols = (dx[:, None] + torch.arange(w))[:, None, None, :]
    return padded[torch.arange(n)[:, None, None, None], torch.arange(c)[None, :, None, None], rows, cols]


class EndToEndNet(SavedModule):
    """With `text_dim` > 0, conditioned on the instruction's embedding as language-conditioned
    behaviour cloning does (BC-Z, RT-1): FiLM on the last feature maps (a per-channel scale and
    shift computed from the instruction, applied before the last ReLU and the keypoints, so that
    the instruction can switch off where a channel fires and pick which object's keypoints to
    read: a shift after the nonlinearity would add a constant to a channel, which a spatial
    softmax ignores), and its projection beside the state in the head."""

    def __init__(self, *, image_size: int, state_dim: int, action_dim: int, channels: list[int], hidden: int,
                 dropout: float, shift: int, text_dim: int = 0):
        super().__init__()
        self.config = {"image_size": image_size, "state_dim": state_dim, "action_dim": action_dim,
                       "channels": list(channels), "hidden": hidden, "dropout": dropout, "shift": shift,
                       "text_dim": text_dim}
        self.shift = shift  # the random-shift augmentation, in training mode only (like dropout)
        layers, width = [], 3 * FRAMES
        for i, c in enumerate(channels):  # the first layer halves the resolution, the others keep it
            layers += [nn.Conv2d(width, c, 5 if i == 0 else 3, stride=2 if i == 0 else 1, padding=2 if i == 0 else 1),
                       nn.ReLU()]
            width = c
        self.conv = nn.Sequential(*layers[:-1])  # the last ReLU comes after FiLM (`keypoints_of`)
        self.keypoints = SpatialSoftmax(((image_size - 1) // 2 + 1,) * 2)  # the first layer's output (stride 2)
        self.state = nn.Sequential(nn.Linear(state_dim, hidden), nn.ReLU())
        self.film = nn.Linear(text_dim, 2 * width) if text_dim else None
        self.text = nn.Sequential(nn.Linear(text_dim, hidden), nn.ReLU()) if text_dim else None
        self.head = nn.Sequential(nn.Linear(2 * width + hidden * (2 if text_dim else 1), hidden), nn.ReLU(),
                                  nn.Dropout(dropout), nn.Linear(hidden, action_dim))

    def forward(self, pixels: torch.Tensor, state: torch.Tensor, text: torch.Tensor | None = None) -> torch.Tensor:
        """pixels: (B, FRAMES * 3, S, S) uint8 or float in [0, 255]; state: (B, state_dim);
        text: (B, text_dim) the instruction's embedding, for a net built with text_dim."""
        parts = [self.state(state)] + ([self.text(text)] if self.film is not None else [])
        return self.head(torch.cat([self.keypoints_of(pixels, text), *parts], dim=1))

    def keypoints_of(self, pixels: torch.Tensor, text: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 2C): the last maps' keypoints, FiLM-conditioned on `text` where the net reads one."""
        x = pixels.float() / 127.5 - 1.0
        if self.training and self.shift:
            x = random_shift(x, self.shift)
        maps = self.conv(x)
        if self.film is not None:
            scale, offset = self.film(text).chunk(2, dim=1)
            maps = maps * (1 + scale[:, :, None, None]) + offset[:, :, None, None]
        return self.keypoints(torch.relu(maps))


class FramesModel:
    """Fit/predict over window rows, like the other models, for a network that reads each
    window's frames (`frames.take(frame_rows)`: pixels here, the spatial variant's maps), the
    state features and, for a language-conditioned one, the instruction's embedding: frame rows,
    states and targets from the windows in memory (`windows.read_windows`). A kind says how to
    build its network (`build`) and may prepare it on the train rows (`prepare`)."""

    def __init__(self, frames, windows, hp, instruction=None):
        """`instruction`: the window rows' instruction embeddings (`data.language.WindowInstructions`),
        for the language-conditioned variant."""
        self.frames, self.windows, self.hp, self.instruction = frames, windows, hp, instruction
        self.history = windows.norm["state_history"]

    def _take(self, rows: np.ndarray) -> dict:
        w = self.windows
        batch = {**self.frame_inputs(w.frame_rows[rows]), "state": state_features(w.state[rows], self.history),
                 "target": w.target[rows]}
        if self.instruction is not None:
            batch["text"] = self.instruction.take(rows)
        return batch

    def frame_inputs(self, frame_rows: np.ndarray) -> dict:
        """A batch's frames as `_forward` reads them, from each window's frame rows (B, FRAMES)."""
        return {"frames": self.frames.take(frame_rows)}

    @staticmethod
    def _forward(model: nn.Module, batch: dict) -> torch.Tensor:
        text = torch.from_numpy(batch["text"]) if "text" in batch else None
        return model(torch.from_numpy(batch["frames"]), torch.from_numpy(batch["state"]), text)

    def dims(self) -> dict:
        """The network's input and output sizes: the state features' width, the action's, the text's."""
        return {"state_dim": state_features(self.windows.state[:1], self.history).shape[1],
                "action_dim": self.windows.target.shape[1],
                "text_dim": 0 if self.instruction is None else self.instruction.dim}

    def build(self) -> nn.Module:
        raise NotImplementedError

    def prepare(self, model: nn.Module, train_rows: np.ndarray) -> None:
        """Anything the network learns from the train rows before training (nothing by default)."""

    def fit(self, train_rows: np.ndarray, val_rows: np.ndarray, seed: int) -> Fitted:
        torch.manual_seed(seed)
        model = self.build()
        self.prepare(model, train_rows)
        return fit(model, self._forward, self._take, train_rows, val_rows, hp=self.hp, seed=seed)

    def predict(self, fitted: Fitted, rows: np.ndarray) -> np.ndarray:
        return predict(fitted.model, self._forward, self._take, rows)


class EndToEndModel(FramesModel):
    """The end-to-end baseline's fits: pixels from `Pixels`."""

    def build(self) -> EndToEndNet:
        return EndToEndNet(image_size=self.frames.frames.shape[-1], channels=self.hp.channels, hidden=self.hp.hidden,
                           dropout=self.hp.dropout, shift=self.hp.shift, **self.dims())


class FramesPolicy:
    """A saved FramesModel network as a policy batched over episodes, like
    `dmlram.deploy.policy.HeadlinePolicy`: per episode the last FRAMES frames (as the kind
    prepares them: `inputs`) and the last `state_history` standardised states, an episode's first
    observation repeated as its history, as the window stage pads it; a language-conditioned
    network reads each episode's instruction (`instruct`, before its first step)."""

    needs_images = True
    embedder = None  # what computes the frames' inputs for several policies at once (none: each its own)

    def __init__(self, model: nn.Module, norm: dict, encoder=None):
        """`encoder`: what embeds a language-conditioned model's instructions (`text_embedder`)."""
        self.model, self.norm, self.encoder, self.text = model.eval(), norm, encoder, None
        self.history = norm["state_history"]
        self.s_mean, self.s_std = np.asarray(norm["state_mean"]), np.asarray(norm["state_std"])
        self.reset()

    def instruct(self, instructions: list[str]) -> None:
        if self.encoder is not None:
            self.text = self.encoder.embed(instructions)

    def reset(self, episodes: int = 1) -> None:
        from collections import deque

        self.frames = [deque(maxlen=FRAMES) for _ in range(episodes)]
        self.states = [deque(maxlen=self.history) for _ in range(episodes)]
        self.text = None

    def inputs(self, images, embedded=None) -> np.ndarray:
        """Each new frame as the network reads it (one per episode)."""
        raise NotImplementedError

    @staticmethod
    def stack(frames: list) -> np.ndarray:
        """One episode's last FRAMES inputs as the network's input for it."""
        raise NotImplementedError

    def select_action(self, images, states, episodes: list[int] | None = None, embedded=None) -> np.ndarray:
        """(N, A) raw actions (float32) for N episodes' new HxWx3 uint8 frames (or their inputs,
        `embedded`, computed by `embedder` for several policies at once) and raw states."""
        from dmlram.data.windows import raw_actions

        which = list(range(len(states))) if episodes is None else list(episodes)
        for frame, state, i in zip(self.inputs(images, embedded), states, which):
            push_history(self.frames[i], frame)
            push_history(self.states[i], (np.asarray(state, np.float64) - self.s_mean) / self.s_std)
        x = np.stack([self.stack(list(self.frames[i])) for i in which])
        window = np.stack([np.concatenate(list(self.states[i])) for i in which]).astype(np.float32)
        text = None
        if self.encoder is not None:
            if self.text is None:
                raise ValueError("a language-conditioned policy needs each episode's instruction first (instruct)")
            text = torch.from_numpy(self.text[which])
        with torch.inference_mode():
            z = self.model(torch.from_numpy(x), torch.from_numpy(state_features(window, self.history)), text).numpy()
        return raw_actions(z, self.norm).astype(np.float32)


class EndToEndPolicy(FramesPolicy):
    """The saved end-to-end model: frames resized as in training, stacked on the channel axis."""

    @classmethod
    def from_files(cls, model_path, norm: dict, language_dir=None) -> EndToEndPolicy:
        """The saved model; a language-conditioned one with the embeddings of the text encoder its
        info names: looked up in `language_dir` (embed_language's table) when given, else
        computed by the encoder."""
        model, info = EndToEndNet.load(model_path)
        return cls(model, norm, text_embedder(info["text_encoder"], language_dir) if model.config.get("text_dim") else None)

    def inputs(self, images, embedded=None) -> np.ndarray:
        return resize_frames(images, self.model.config["image_size"])

    @staticmethod
    def stack(frames: list) -> np.ndarray:
        return np.concatenate(frames)


def with_language_twin(name: str, twin: str, language_dir, encoder: str, frame_rows: np.ndarray) -> dict:
    """{model: None} and, where the dataset's instructions vary (embed_language wrote embeddings),
    {twin: (the window rows' instruction embeddings, the encoder's info)}: a model and its
    language-conditioned twin, as train_end_to_end and train_spatial fit them."""
    from dmlram.data.language import Instructions, not_run_reason

    models = {name: None}
    if not_run_reason(language_dir) is None:
        text = Instructions(language_dir, encoder)
        models[twin] = (text.for_windows(frame_rows), text.info)
    return models


def text_embedder(text_encoder: dict, language_dir=None):
    """What embeds a language model's instructions (`.embed(texts)`): embed_language's table of
    the encoder its info names (`language_dir`), or that encoder itself."""
    if language_dir is not None:
        from dmlram.data.language import Instructions

        return Instructions(language_dir, text_encoder["encoder"])
    from dmlram.features.text import TextEncoder

    return TextEncoder(text_encoder["encoder"], seed=text_encoder.get("seed", 0))
