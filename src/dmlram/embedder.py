"""Embed every frame of steps.parquet once with a frozen backbone, streamed in batches
(the featurize stage; the file it writes is described in dmlram.features)."""

from __future__ import annotations

import json
import logging
import time

import numpy as np
import psutil
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from . import timing
from .arrow import to_fixed_list
from .atomic import atomic_path
from .backbones import architecture, build_embedder, preprocess_for, resolve_device, resolve_precision, resolve_weights, spec
from .contract import decode_image, iter_images, read_meta
from .errors import ContractError
from .features import META_KEY
from .progress import progress

log = logging.getLogger(__name__)


class Embedder:
    """A backbone ready for batched inference with the chosen device and precision."""

    def __init__(self, name: str, weights: str, input_size: int | None, precision: str, device: str, seed: int):
        self.name = name
        self.seed = seed
        self.device = resolve_device(device)
        self.dtype = resolve_precision(precision, self.device)
        self.weights = resolve_weights(name, weights)
        self.preprocess = preprocess_for(name, input_size)
        model = build_embedder(name, self.weights, self.preprocess.crop, seed)
        self.channels_last = architecture(name)[0] != "vit"  # oneDNN's conv kernels are fastest in NHWC; ViT is mostly matmuls
        if self.channels_last:
            model = model.to(memory_format=torch.channels_last)
        self.model = model.to(self.device, self.dtype)

    @torch.inference_mode()
    def embed(self, batch_uint8: torch.Tensor) -> np.ndarray:
        x = self.preprocess(batch_uint8.to(self.device))
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return self.model(x.to(self.dtype)).float().cpu().numpy()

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
            "seed": self.seed,
            "torch": torch.__version__,
        }

    @classmethod
    def from_description(cls, desc: dict, device: str = "auto") -> Embedder:
        """The embedder that `describe()` described, e.g. to embed new frames exactly as the
        features a model was trained on were embedded."""
        weights = desc["weights_detail"] if desc["weights_used"] == "file" else desc["weights_used"]
        precision = {"float32": "fp32", "bfloat16": "bf16"}[desc["precision"]]
        return cls(desc["backbone"], weights, desc["input_size"], precision, device, desc["seed"])


def decode_batch(images: list[bytes], first_row: int = 0, source: str = "") -> torch.Tensor:
    """Encoded frames to a uint8 NCHW batch."""
    arrays = []
    for i, data in enumerate(images):
        try:
            arrays.append(decode_image(data))
        except Exception as exc:
            raise ContractError(f"{source}: the image of row {first_row + i} cannot be decoded ({type(exc).__name__}); "
                                "re-create the file with `dvc repro --force fetch`") from None
    return torch.from_numpy(np.stack(arrays)).permute(0, 3, 1, 2)


def featurize(steps_path, out_path, embedder: Embedder, *, batch_size: int) -> dict:
    meta = read_meta(steps_path)
    n = meta["steps"]
    dim = spec(embedder.name).dim
    schema = pa.schema([("embedding", pa.list_(pa.float32(), dim))])
    proc = psutil.Process()
    peak_rss = proc.memory_info().rss
    start = time.perf_counter()
    done = 0
    bar = progress(total=n, desc=f"featurize {meta['dataset']}/{embedder.name}", unit="frame")
    with atomic_path(out_path) as tmp, pq.ParquetWriter(tmp, schema) as writer, bar:
        for images in iter_images(steps_path, batch_size):
            emb = embedder.embed(decode_batch(images, done, str(steps_path)))
            if not np.isfinite(emb).all():
                raise ContractError(f"{embedder.name}: non-finite embedding at frames {done}..{done + len(images) - 1}")
            writer.write_table(pa.table({"embedding": to_fixed_list(emb, np.float32)}, schema=schema))
            done += len(images)
            bar.update(len(images))
            peak_rss = max(peak_rss, proc.memory_info().rss)
        seconds = time.perf_counter() - start
        info = {**embedder.describe(), "dataset": meta["dataset"], "frames": done, "batch_size": batch_size}
        writer.add_key_value_metadata({META_KEY: json.dumps(info)})
    speed = {"frames": done, "embed_s": round(seconds, 3), "frames_per_s": round(done / seconds, 2) if seconds else None,
             "peak_rss_mib": round(peak_rss / 2**20, 1)}
    timing.record(**speed)
    log.info("%s/%s: %d frames at %.1f frames/s (%s, %s weights)", meta["dataset"], embedder.name, done,
             speed["frames_per_s"] or 0, info["precision"], info["weights_used"])
    return {**info, **speed}
