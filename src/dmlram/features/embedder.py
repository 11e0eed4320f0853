"""A frozen backbone ready for batched inference (`Embedder`); dmlram.features.featurize runs it over a
dataset, in this process or in Ray actors."""

from __future__ import annotations

import numpy as np
import torch

from dmlram.data.features import PRECISIONS
from dmlram.features.backbones import architecture, build_embedder, preprocess_for, resolve_device, resolve_precision, resolve_weights, spec
from dmlram.features.inference import BatchRunner, compile_frozen, fold_batchnorm, forward_gflop, hardware, should_compile


class Embedder:
    """A backbone ready for batched inference with the chosen device and precision, made fast as
    dmlram.features.inference describes (BatchNorm folded, channels-last convnets, torch.compile where it
    pays: `prepare`), and describing what it did."""

    def __init__(self, name: str, weights: str, input_size: int | None, precision: str, device: str, seed: int):
        self.name = name
        self.seed = seed
        self.device = resolve_device(device)
        self.dtype = resolve_precision(precision, self.device)
        self.weights = resolve_weights(name, weights)
        self.preprocess = preprocess_for(name, input_size)
        self.arch = architecture(name)[0]
        model, self.batchnorm_folded = fold_batchnorm(build_embedder(name, self.weights, self.preprocess.crop, seed))
        self.memory_format = torch.channels_last if spec(name).channels_last else torch.contiguous_format
        self.model = model.to(self.device, self.dtype, memory_format=self.memory_format)
        self._run = self.model
        self.compiled, self.compile_reason = False, "not asked (Embedder.prepare)"

    def gflop_per_frame(self) -> float:
        crop = self.preprocess.crop
        x = torch.zeros(1, 3, crop, crop, dtype=self.dtype, device=self.device)
        return forward_gflop(self.model, x.contiguous(memory_format=self.memory_format))

    def prepare(self, frames: int, batch_size: int, compile: str = "auto") -> None:
        """Choose the execution for a run of `frames` frames: torch.compile where it pays
        (`dmlram.features.inference.should_compile`; image.compile: auto | always | never)."""
        self.compiled, self.compile_reason = should_compile(self.arch, compile, lambda: frames * self.gflop_per_frame())
        self._run = BatchRunner(compile_frozen(self.model) if self.compiled else self.model, batch_size, self.memory_format)

    @torch.inference_mode()
    def embed(self, batch_uint8: torch.Tensor) -> np.ndarray:
        x = self.preprocess(batch_uint8.to(self.device))
        x = x.to(self.dtype).contiguous(memory_format=self.memory_format)
        return self._run(x).float().cpu().numpy()

    def describe(self) -> dict:
        return {
            "backbone": self.name,
            "layer": spec(self.name).layer,
            "dim": spec(self.name).dim,
            "weights_requested": self.weights.requested,
            "weights_used": self.weights.used,
            "weights_detail": self.weights.detail,
            "input_size": self.preprocess.crop,
            "resize": self.preprocess.resize,
            "precision": str(self.dtype).replace("torch.", ""),
            "device": str(self.device),
            "hardware": hardware(self.device),
            "execution": {
                "batchnorm_folded": self.batchnorm_folded,
                "channels_last": self.memory_format == torch.channels_last,
                "compiled": self.compiled,
                "compile_reason": self.compile_reason,
            },
            "seed": self.seed,
            "torch": torch.__version__,
        }

    @classmethod
    def from_description(cls, desc: dict, device: str = "auto") -> Embedder:
        """The embedder that `describe()` described, e.g. to embed new frames exactly as the
        features a model was trained on were embedded (eager: compiled and eager agree to cos >= 0.9999)."""
        weights = desc["weights_detail"] if desc["weights_used"] == "file" else desc["weights_used"]
        precision = PRECISIONS[desc["precision"]]
        return cls(desc["backbone"], weights, desc["input_size"], precision, device, desc["seed"])
