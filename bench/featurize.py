"""Backbone throughput on this machine: a naive loop vs the featurize stage's own path.

(a) naive: one image at a time, fp32, the weights' own PIL transforms, no inference mode tricks.
(b) stage: dmlram.features.Embedder as featurize runs it (batched, channels-last for CNNs,
    inference mode, precision `auto`), at 224 and at the default `image.input_size`.
Also: the machine's matmul peak (fp32 and bf16, measured in the same run) and the fraction of
it that (b) reaches, from the FLOPs torch counts for one forward pass.

    python bench/featurize.py [--frames 48] [--backbones vgg16 resnet vit] [--json out.json]
"""

import argparse
import json
import platform
import time

import numpy as np
import torch
from PIL import Image
from torch.utils.flop_counter import FlopCounterMode

from dmlram.backbones import SPECS, build_embedder, resolve_weights
from dmlram.embedder import Embedder


def matmul_peak(dtype: torch.dtype, n: int, seconds: float = 3.0) -> float:
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    start, count = time.perf_counter(), 0
    while time.perf_counter() - start < seconds:
        a @ b
        count += 1
    return 2 * n**3 * count / (time.perf_counter() - start)


def forward_flops(embedder: Embedder) -> float:
    x = torch.zeros(1, 3, embedder.preprocess.crop, embedder.preprocess.crop, dtype=embedder.dtype)
    with FlopCounterMode(display=False) as counter, torch.inference_mode():
        embedder.model(x)
    return float(counter.get_total_flops())


def naive_fps(name: str, images: list[np.ndarray]) -> float:
    model = build_embedder(name, resolve_weights(name, "random"), 224, seed=0)
    transform = SPECS[name].weights.transforms()
    start = time.perf_counter()
    with torch.no_grad():
        for img in images:
            model(transform(Image.fromarray(img))[None])
    return len(images) / (time.perf_counter() - start)


def stage_fps(embedder: Embedder, images: list[np.ndarray], batch: int) -> float:
    tensor = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2)
    embedder.embed(tensor[:batch])  # warm-up: oneDNN picks its kernels on the first call
    start = time.perf_counter()
    for s in range(0, len(tensor), batch):
        embedder.embed(tensor[s:s + batch])
    return len(tensor) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=48)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--small", type=int, default=64, help="the default image.input_size")
    parser.add_argument("--backbones", nargs="+", default=list(SPECS))
    parser.add_argument("--json")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (224, 224, 3), dtype=np.uint8) for _ in range(args.frames)]
    peaks = {"fp32": matmul_peak(torch.float32, 2048)}
    peaks["bf16"] = matmul_peak(torch.bfloat16, 2048 if Embedder("resnet", "random", 32, "auto", "cpu", 0).dtype == torch.bfloat16 else 512)
    print(f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, torch {torch.__version__}")
    print(f"matmul peak: fp32 {peaks['fp32'] / 1e9:.0f} GFLOP/s, bf16 {peaks['bf16'] / 1e9:.0f} GFLOP/s")
    rows = []
    for name in args.backbones:
        naive = naive_fps(name, images[: max(8, args.frames // 4)])
        row = {"backbone": name, "naive_fp32_224": naive}
        for size in (224, args.small):
            e = Embedder(name, "random", size, "auto", "auto", seed=0)
            fps = stage_fps(e, images, args.batch)
            precision = "bf16" if e.dtype == torch.bfloat16 else "fp32"
            flops = forward_flops(e)
            row[f"stage_{size}"] = fps
            row[f"stage_{size}_precision"] = precision
            row[f"stage_{size}_peak_fraction"] = fps * flops / peaks[precision]
            row[f"gflop_per_frame_{size}"] = flops / 1e9
        rows.append(row)
        print(f"{name:7s} naive fp32@224 {naive:6.1f} f/s | stage@224 ({row['stage_224_precision']}) "
              f"{row['stage_224']:6.1f} f/s = {100 * row['stage_224_peak_fraction']:.0f}% of matmul peak "
              f"({row['gflop_per_frame_224']:.1f} GFLOP/frame) | stage@{args.small} {row[f'stage_{args.small}']:6.1f} f/s",
              flush=True)
    if args.json:
        json.dump({"peaks_flops": peaks, "rows": rows}, open(args.json, "w"), indent=2)


if __name__ == "__main__":
    main()
