"""Frozen torchvision backbones as frame embedders, and where their weights come from.

The embedding of each backbone (one place documents it):
  vgg16  -> fc7: the 4096-d output of the second fully connected layer, after its ReLU
  resnet -> ResNet-50's global-average-pooled 2048-d features (input of the final fc)
  vit    -> ViT-B/16's 768-d class token after the encoder's final LayerNorm (input of the head)

Preprocessing is each weights enum's own (resize, centre crop, ImageNet mean/std), except that
`input_size` may shrink the crop (and the resize with it) to trade accuracy for speed on small
CPUs; ViT's position embeddings are then interpolated by torchvision's own helper.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch
from torch import nn
from torchvision import models
from torchvision.models.vision_transformer import interpolate_embeddings

from .errors import WeightsError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BackboneSpec:
    build: Callable[..., nn.Module]
    weights: models.WeightsEnum
    layer: str
    dim: int


SPECS: dict[str, BackboneSpec] = {
    "vgg16": BackboneSpec(models.vgg16, models.VGG16_Weights.IMAGENET1K_V1, "fc7 (classifier[4], after ReLU)", 4096),
    "resnet": BackboneSpec(models.resnet50, models.ResNet50_Weights.IMAGENET1K_V2, "avgpool (2048, input of fc)", 2048),
    "vit": BackboneSpec(models.vit_b_16, models.ViT_B_16_Weights.IMAGENET1K_V1, "class token after encoder LayerNorm (768)", 768),
}


def checkpoint_path(name: str) -> Path:
    """Where torchvision keeps (and looks for) the ImageNet file of this backbone."""
    url = SPECS[name].weights.url
    return Path(torch.hub.get_dir()) / "checkpoints" / os.path.basename(url)


def _imagenet_state(name: str) -> dict:
    spec = SPECS[name]
    path = checkpoint_path(name)
    if path.is_file():
        return torch.load(path, map_location="cpu", weights_only=True)
    try:  # online: torchvision downloads into the same cache
        return spec.weights.get_state_dict(progress=False, check_hash=True)
    except Exception as exc:
        raise WeightsError(
            f"image.weights=imagenet: {path.name} for {name} is not in torch's cache and could not be "
            f"downloaded ({type(exc).__name__}); place {path.name} (from {spec.weights.url}) in "
            f"{path.parent}, or set image.weights to auto, random or a state-dict path"
        ) from None


@dataclass
class ResolvedWeights:
    requested: str
    used: str  # imagenet | random | file
    detail: str  # file name or reason
    state: dict | None


def resolve_weights(name: str, requested: str) -> ResolvedWeights:
    if requested == "random":
        return ResolvedWeights(requested, "random", "seeded random initialisation", None)
    if requested == "imagenet":
        return ResolvedWeights(requested, "imagenet", checkpoint_path(name).name, _imagenet_state(name))
    if requested == "auto":
        try:
            return ResolvedWeights(requested, "imagenet", checkpoint_path(name).name, _imagenet_state(name))
        except WeightsError:
            reason = f"ImageNet file {checkpoint_path(name).name} not in {checkpoint_path(name).parent} and not downloadable"
            log.warning("%s: %s; using RANDOM weights: features are not pre-trained", name, reason)
            return ResolvedWeights(requested, "random", f"auto fallback: {reason}", None)
    path = Path(requested)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise WeightsError(f"image.weights={requested}: cannot be read as a torch state dict ({type(exc).__name__}: {exc})") from None
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise WeightsError(f"image.weights={requested}: holds a {type(state).__name__}, expected a state dict")
    return ResolvedWeights(requested, "file", str(path), state)


def _load(model: nn.Module, state: dict, name: str, origin: str) -> None:
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).split("\n")[1].strip() if "\n" in str(exc) else str(exc)
        raise WeightsError(
            f"image.weights={origin}: does not fit torchvision's {SPECS[name].build.__name__} "
            f"({first[:200]}); give a state dict saved from that architecture"
        ) from None


def build_embedder(name: str, weights: ResolvedWeights, input_size: int, seed: int) -> nn.Module:
    """The frozen backbone, cut at its embedding layer, in eval mode."""
    spec = SPECS[name]
    torch.manual_seed(seed)  # 'random' weights are the same for the same seed
    if name == "vit":
        model = spec.build(image_size=input_size)
        state = weights.state
        if state is not None and input_size != 224:
            state = interpolate_embeddings(input_size, 16, state)
    else:
        model = spec.build()
        state = weights.state
    if state is not None:
        _load(model, state, name, weights.requested)
    if name == "vgg16":
        model.classifier = model.classifier[:5]  # fc6, relu, dropout, fc7, relu
    elif name == "resnet":
        model.fc = nn.Identity()
    else:
        model.heads = nn.Identity()
    model.eval().requires_grad_(False)
    return model


@dataclass(frozen=True)
class Preprocess:
    """Batch preprocessing on uint8 NCHW tensors, mirroring the weights enum's transforms."""

    resize: int
    crop: int
    mean: tuple
    std: tuple

    def __call__(self, batch: torch.Tensor) -> torch.Tensor:
        from torchvision.transforms.v2 import functional as F

        x = F.resize(batch, [self.resize], antialias=True)
        x = F.center_crop(x, [self.crop])
        x = x.float().div_(255)
        return F.normalize(x, list(self.mean), list(self.std))


def preprocess_for(name: str, input_size: int | None) -> Preprocess:
    t = SPECS[name].weights.transforms()
    crop = int(t.crop_size[0])
    resize = int(t.resize_size[0])
    if input_size and input_size != crop:
        resize = int(math.ceil(resize * input_size / crop))
        crop = input_size
    return Preprocess(resize, crop, tuple(t.mean), tuple(t.std))


def bf16_supported(device: torch.device) -> bool:
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    cpu = torch.cpu
    # without AMX or AVX512-BF16, bf16 matmul is emulated and far slower than fp32
    return bool(getattr(cpu, "_is_amx_tile_supported", lambda: False)()
                or getattr(cpu, "_is_avx512_bf16_supported", lambda: False)())


def resolve_device(requested: str) -> torch.device:
    if requested == "cuda" and not torch.cuda.is_available():
        raise WeightsError("image.device=cuda: no CUDA device is visible; use auto or cpu")
    if requested == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(requested)


def resolve_precision(requested: str, device: torch.device) -> torch.dtype:
    if requested == "fp32":
        return torch.float32
    if requested == "bf16":
        return torch.bfloat16
    return torch.bfloat16 if bf16_supported(device) else torch.float32
