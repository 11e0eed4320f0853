"""The exported headline model (`models/<D>/headline/`) and a small API to run it step by step.

    from dmlram.predictor import HeadlinePredictor
    policy = HeadlinePredictor.load("models/sim_kuka/headline")
    policy.reset()
    action = policy.step(rgb_uint8_hxwx3, raw_state_vector)   # raw action units

`step` embeds only the new frame: the two earlier frames' embeddings and the recent states are
kept, and the first observation of an episode is repeated as history, as in training.
"""

from __future__ import annotations

import json
import pickle
from collections import deque
from pathlib import Path

import numpy as np
import torch

from .errors import ContractError
from .export import FILES, MANIFEST


class HeadlinePredictor:
    def __init__(self, folder):
        from .embedder import Embedder
        from .fusion import FusionCNN
        from .image_model import ImageHead

        folder = Path(folder)
        if not (folder / MANIFEST).is_file():
            raise ContractError(f"{folder}: no {MANIFEST}; run `dvc repro` (the export stage writes it)")
        self.manifest = m = json.loads((folder / MANIFEST).read_text())
        self.norm = json.loads((folder / FILES["norm"]).read_text())
        device = "cpu" if m["features"]["device"] == "cpu" else "auto"
        self.embedder = Embedder.from_description(m["features"], device=device)
        self.head, _ = ImageHead.load(folder / FILES["image_head"])
        self.state_model = pickle.loads((folder / FILES["state_model"]).read_bytes())
        if hasattr(self.state_model, "n_jobs"):
            self.state_model.n_jobs = 1  # one row per step: worker threads cost more than they save
        self.fusion, _ = FusionCNN.load(folder / FILES["fusion"])
        self.s_mean, self.s_std = np.asarray(self.norm["state_mean"]), np.asarray(self.norm["state_std"])
        self.a_mean, self.a_std = np.asarray(self.norm["action_mean"]), np.asarray(self.norm["action_std"])
        self.reset()

    @classmethod
    def load(cls, folder) -> HeadlinePredictor:
        return cls(folder)

    def reset(self) -> None:
        self.embeddings: deque = deque(maxlen=self.manifest["frames"])
        self.states: deque = deque(maxlen=self.manifest["state_history"])

    def _push(self, queue: deque, item) -> None:
        if not queue:  # an episode's first observation is its own history
            queue.extend([item] * (queue.maxlen - 1))
        queue.append(item)

    @torch.inference_mode()
    def step(self, image: np.ndarray, state: np.ndarray) -> np.ndarray:
        from .fusion import stack_inputs
        from .windows import state_features

        if image.ndim != 3 or image.shape[2] != 3:
            raise ContractError(f"image must be HxWx3 uint8, got shape {image.shape}")
        frame = torch.from_numpy(np.array(image, np.uint8)).permute(2, 0, 1)[None]
        self._push(self.embeddings, torch.from_numpy(self.embedder.embed(frame))[0])
        self._push(self.states, (np.asarray(state, np.float64) - self.s_mean) / self.s_std)
        frames = torch.stack(list(self.embeddings))[None]
        image_pred = self.head(frames).numpy()
        window = np.concatenate(list(self.states))[None].astype(np.float32)
        state_pred = self.state_model.predict(state_features(window, self.manifest["state_history"]))
        x = torch.from_numpy(stack_inputs(image_pred, state_pred))
        return (self.fusion(x).numpy()[0] * self.a_std + self.a_mean).astype(np.float32)
