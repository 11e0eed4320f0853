"""Spatial features: a frozen backbone's mid-level feature map per frame (the spatial variant).

A globally pooled embedding keeps little of where a small object is; a map from a middle layer
(stride 8 for the convnets, ViT's 16-px patch tokens) still does. `MapEmbedder` runs the frozen
backbone up to that layer (`BackboneSpec.trunk`; its name in `map_layer`) on the whole frame at
its recorded size: no resize and no centre crop, which would cut the table's edges, only the
architecture's normalisation. The backbone's weights are what image.weights states for it, as
for the pooled features. The maps feed `dmlram.models.spatial` (a learned 1x1 convolution and a
spatial softmax), in training and in the closed loop alike (`describe` / `from_description`).
"""

from __future__ import annotations

import numpy as np
import torch

MAP_DTYPE = np.float16  # how maps are held: half the memory, the head casts each batch
BATCH = 64  # frames per forward pass


class MapEmbedder:
    def __init__(self, backbone: str, weights: str, frame_hw: tuple[int, int], seed: int):
        from dmlram.features.backbones import build_classifier, preprocess_for, resolve_weights, spec

        s = spec(backbone)
        if s.trunk is None:
            raise ValueError(f"{backbone}: no spatial map is defined for it (dmlram.features.backbones.SPECS)")
        h, w = self.frame_hw = (int(frame_hw[0]), int(frame_hw[1]))
        if s.trunk.__name__ == "_VitTokens" and (h != w or h % 16):
            raise ValueError(f"{backbone}: its patch-token map needs square frames of a multiple of 16 px, not {h}x{w}")
        resolved = resolve_weights(backbone, weights)
        self.backbone, self.weights, self.seed = backbone, weights, seed
        self.weights_used, self.layer = resolved.used, s.map_layer
        self.trunk = s.trunk(build_classifier(backbone, resolved, h, seed)).eval().requires_grad_(False)
        norm = preprocess_for(backbone, None)
        self.mean = torch.tensor(norm.mean).view(1, 3, 1, 1)
        self.std = torch.tensor(norm.std).view(1, 3, 1, 1)
        with torch.inference_mode():
            self.shape = tuple(self.trunk(torch.zeros(1, 3, h, w)).shape[1:])  # (C, H, W)

    def describe(self) -> dict:
        return {"backbone": self.backbone, "weights": self.weights, "weights_used": self.weights_used,
                "layer": self.layer, "frame_hw": list(self.frame_hw), "seed": self.seed, "shape": list(self.shape)}

    @classmethod
    def from_description(cls, d: dict) -> MapEmbedder:
        m = cls(d["backbone"], d["weights"], d["frame_hw"], d["seed"])
        if list(m.shape) != list(d["shape"]):
            raise ValueError(f"{d['backbone']}: its map is {m.shape} here, the model was trained on {d['shape']}")
        return m

    def maps(self, rgbs) -> np.ndarray:
        """(N, C, H, W) MAP_DTYPE maps of N HxWx3 uint8 frames (the dataset's recorded size)."""
        frames = np.asarray(rgbs, np.uint8)
        if frames.ndim != 4 or frames.shape[1:] != (*self.frame_hw, 3):
            raise ValueError(f"frames of shape {frames.shape}; the spatial maps want (N, {self.frame_hw[0]}, "
                             f"{self.frame_hw[1]}, 3) uint8, the dataset's recorded size")
        out = np.empty((len(frames), *self.shape), MAP_DTYPE)
        with torch.inference_mode():
            for i in range(0, len(frames), BATCH):
                x = torch.from_numpy(frames[i:i + BATCH]).permute(0, 3, 1, 2).float().div_(255)
                out[i:i + BATCH] = self.trunk((x - self.mean) / self.std).numpy()
        return out
