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
import shutil
from collections import deque
from pathlib import Path

import numpy as np
import torch

from .atomic import atomic_path
from .errors import ContractError

MANIFEST = "headline.json"


def export_headline(folder, dataset: str, backbone: str, regressor: str, norm: dict, features: dict,
                    head_params: dict, seed: int, models_dir) -> None:
    models_dir = Path(models_dir)
    manifest = {
        "dataset": dataset, "backbone": backbone, "regressor": regressor, "seed": seed,
        "features": features, "head": head_params, "frames": norm["frames"],
        "state_history": norm["state_history"], "action_names": norm["action_names"],
    }
    with atomic_path(folder, is_dir=True) as tmp:
        shutil.copy(models_dir / f"image-{backbone}.pt", tmp / "image_head.pt")
        shutil.copy(models_dir / f"state-{regressor}.pkl", tmp / "state_model.pkl")
        shutil.copy(models_dir / f"fusion-{backbone}+{regressor}.pt", tmp / "fusion.pt")
        (tmp / "norm.json").write_text(json.dumps(norm, indent=2))
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2))


class HeadlinePredictor:
    def __init__(self, folder):
        from .features import Embedder
        from .fusion import FusionCNN
        from .image_model import ImageHead

        folder = Path(folder)
        if not (folder / MANIFEST).is_file():
            raise ContractError(f"{folder}: no {MANIFEST}; run `dvc repro` (evaluate exports the headline model)")
        self.manifest = m = json.loads((folder / MANIFEST).read_text())
        self.norm = json.loads((folder / "norm.json").read_text())
        f = m["features"]
        weights = {"file": f["weights_detail"]}.get(f["weights_used"], f["weights_used"])
        precision = {"float32": "fp32", "bfloat16": "bf16"}[f["precision"]]
        self.embedder = Embedder(m["backbone"], weights, f["input_size"], precision,
                                 "cpu" if f["device"] == "cpu" else "auto", m["seed"])
        head = torch.load(folder / "image_head.pt", weights_only=False)
        a = len(m["action_names"])
        self.head = ImageHead(head["dim"], a, head["head"]["hidden"], head["head"]["dropout"])
        self.head.load_state_dict(head["state_dict"])
        self.head.eval()
        self.state_model = pickle.loads((folder / "state_model.pkl").read_bytes())
        if hasattr(self.state_model, "n_jobs"):
            self.state_model.n_jobs = 1  # one row per step: worker threads cost more than they save
        fusion = torch.load(folder / "fusion.pt", weights_only=False)
        self.fusion = FusionCNN(a, fusion["fusion"]["channels"], fusion["fusion"]["kernel_size"])
        self.fusion.load_state_dict(fusion["state_dict"])
        self.fusion.eval()
        self.s_mean, self.s_std = np.asarray(self.norm["state_mean"]), np.asarray(self.norm["state_std"])
        self.a_mean, self.a_std = np.asarray(self.norm["action_mean"]), np.asarray(self.norm["action_std"])
        self.reset()

    @classmethod
    def load(cls, folder) -> "HeadlinePredictor":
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
        from .state_models import state_features

        if image.ndim != 3 or image.shape[2] != 3:
            raise ContractError(f"image must be HxWx3 uint8, got shape {image.shape}")
        frame = torch.from_numpy(np.array(image, np.uint8)).permute(2, 0, 1)[None]
        self._push(self.embeddings, torch.from_numpy(self.embedder.embed(frame))[0])
        self._push(self.states, (np.asarray(state, np.float64) - self.s_mean) / self.s_std)
        frames = torch.stack(list(self.embeddings))[None]
        image_pred = self.head(frames).numpy()
        window = np.concatenate(list(self.states))[None].astype(np.float32)
        state_pred = self.state_model.predict(state_features(window, self.manifest["state_history"]))
        x = torch.from_numpy(np.stack([image_pred, state_pred], axis=1).astype(np.float32))
        return (self.fusion(x).numpy()[0] * self.a_std + self.a_mean).astype(np.float32)
