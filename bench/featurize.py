"""Backbone throughput on this machine, beside its matmul peak (`make bench`).

Per backbone and precision (fp32 always, bf16 where the CPU has AMX or AVX512-BF16), at 224 px:
  naive     one image at a time, fp32, the weights' own PIL transforms (what a first script does)
  plain     batched, inference mode, channels-last convnets: the stage's path before the
            optimisations of dmlram.features.inference (nothing folded, not compiled)
  eager     the stage's eager path: dmlram.features.embedder.Embedder (BatchNorm folded, ...)
  compiled  the same through torch.compile (inductor, freezing), with its compile time and the
            number of frames after which it pays off against `eager`
and, from the FLOPs torch counts for one forward pass, the share of the matmul peak (measured in
the same run, same precision) each reaches. Then the whole featurize stage, fixed cost included,
at the default params (fetch + featurize of sim_kuka in a scratch directory), through Ray Data and through the
single-process path, on the same data in the same run.

    python bench/featurize.py [--frames 64] [--backbones vgg16 resnet vit efficientnet]
                              [--no-compile] [--no-stage | --stage-only] [--stage-episodes N]
                              [--json bench/results/featurize-<isa>.json]
"""

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import yaml
from PIL import Image

from dmlram.features.backbones import SPECS, bf16_supported, build_embedder, resolve_weights
from dmlram.features.embedder import Embedder
from dmlram.features.inference import BatchRunner, compile_frozen, cpu_model, forward_gflop, isa

ROOT = Path(__file__).resolve().parents[1]
SIZE = 224


def matmul_peak(dtype: torch.dtype, n: int = 2048, seconds: float = 3.0) -> float:
    """FLOP/s of a large square matmul: the most this CPU does at this precision."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    start, count = time.perf_counter(), 0
    while time.perf_counter() - start < seconds:
        a @ b
        count += 1
    return 2 * n**3 * count / (time.perf_counter() - start)


def naive_fps(name: str, images: list[np.ndarray]) -> float:
    model = build_embedder(name, resolve_weights(name, "random"), SIZE, seed=0)
    transform = SPECS[name].weights.transforms() if SPECS[name].weights else None
    start = time.perf_counter()
    with torch.no_grad():
        for img in images:
            x = transform(Image.fromarray(img))[None] if transform else \
                torch.from_numpy(img).permute(2, 0, 1)[None].float().div(255)
            model(x)
    return len(images) / (time.perf_counter() - start)


def timed_fps(run, inputs: torch.Tensor, batch: int) -> float:
    with torch.inference_mode():
        run(inputs[:batch])  # warm-up: oneDNN picks its kernels on the first call
        start = time.perf_counter()
        for s in range(0, len(inputs), batch):
            run(inputs[s:s + batch])
    return len(inputs) / (time.perf_counter() - start)


def measure(name: str, precision: str, images: list[np.ndarray], args, peak: float) -> dict:
    e = Embedder(name, "random", SIZE, precision, "cpu", seed=0)
    batch = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2)
    x = e.preprocess(batch).to(e.dtype).contiguous(memory_format=e.memory_format)
    gflop = forward_gflop(e.model, x[:1])
    plain = build_embedder(name, resolve_weights(name, "random"), SIZE, seed=0).to(e.dtype, memory_format=e.memory_format)
    row = {"backbone": name, "precision": precision, "gflop_per_frame": round(gflop, 3),
           "batchnorm_folded": e.batchnorm_folded}
    row["plain_fps"] = timed_fps(plain, x, args.batch)
    row["eager_fps"] = timed_fps(e.model, x, args.batch)
    if args.compile:
        start = time.perf_counter()
        runner = BatchRunner(compile_frozen(e.model), args.batch, e.memory_format)
        with torch.inference_mode():
            runner(x[:args.batch])
        row["compile_s"] = time.perf_counter() - start
        row["compiled_fps"] = timed_fps(runner, x, args.batch)
        saved = 1 / row["eager_fps"] - 1 / row["compiled_fps"]  # seconds per frame
        row["compile_pays_after_frames"] = round(row["compile_s"] / saved) if saved > 0 else None
        torch._dynamo.reset()
    for key in ("plain", "eager", "compiled"):
        if f"{key}_fps" in row:
            row[f"{key}_peak_fraction"] = row[f"{key}_fps"] * gflop * 1e9 / peak
    return row


def whole_stage(dataset: str, backbones: list[str], episodes: int | None) -> list[dict]:
    """fetch + featurize at the default params (optionally more episodes) in a scratch directory,
    featurize run once per engine (Ray Data, then the single-process path) on the same data, with
    one private Ray head; featurize's own timing."""
    from dmlram.core.cluster import private_head

    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    if episodes:
        params["data"][dataset]["episodes"] = episodes
    size = params["image"]["input_size"]
    results = []
    with tempfile.TemporaryDirectory() as tmp, private_head() as head:
        shutil.copytree(ROOT / "stages", Path(tmp) / "stages")
        (Path(tmp) / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
        env = head.environ()
        subprocess.run([sys.executable, "stages/fetch.py", dataset], cwd=tmp, check=True, capture_output=True, env=env)
        for backbone in backbones:
            for engine in ("ray", "local"):
                subprocess.run([sys.executable, "stages/featurize.py", dataset, backbone], cwd=tmp, check=True,
                               capture_output=True, env={**env, "DMLRAM_ENGINE": engine})
                timing = json.loads((Path(tmp) / "metrics" / "timing" / f"featurize@{dataset}-{backbone}.json").read_text())
                results.append({
                    "backbone": backbone, "dataset": dataset, "engine": engine, "frames": timing["frames"],
                    "input_size": size.get(backbone.removesuffix("_random")) if isinstance(size, dict) else size,
                    "total_s": timing["total_s"], "startup_s": timing["startup_s"], "embed_s": timing["embed_s"],
                    "embed_fps": timing["frames_per_s"], "stage_fps": timing["frames"] / timing["total_s"],
                    "compiled": timing.get("compiled")})
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=64)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--backbones", nargs="+", default=list(SPECS))
    parser.add_argument("--no-compile", dest="compile", action="store_false")
    parser.add_argument("--no-stage", dest="stage", action="store_false")
    parser.add_argument("--stage-only", action="store_true", help="only the whole-stage runs (Ray vs single process)")
    parser.add_argument("--stage-dataset", default="sim_kuka")
    parser.add_argument("--stage-episodes", type=int, help="episodes of the stage run (default: params.yaml's)")
    parser.add_argument("--json", help=f"default: bench/results/featurize-{isa()}.json")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (SIZE, SIZE, 3), dtype=np.uint8) for _ in range(args.frames)]
    precisions = ["fp32"] + (["bf16"] if bf16_supported(torch.device("cpu")) else [])
    peaks = {p: matmul_peak(torch.float32 if p == "fp32" else torch.bfloat16) for p in precisions}
    print(f"{cpu_model()} ({isa()}), {torch.get_num_threads()} threads, torch {torch.__version__}")
    print("matmul peak: " + ", ".join(f"{p} {v / 1e9:.0f} GFLOP/s" for p, v in peaks.items())
          + ("" if "bf16" in peaks else " (bf16 not measured: no AMX or AVX512-BF16, it would be emulated)"))
    print(f"{'backbone':13s} {'prec':4s} {'GFLOP/f':>7s} {'naive':>6s} {'plain':>13s} {'eager':>13s} "
          f"{'compiled':>13s} {'compile_s':>9s} {'pays after':>10s}")
    rows = []
    for name in [] if args.stage_only else args.backbones:
        naive = naive_fps(name, images[: max(8, args.frames // 4)])
        for precision in precisions:
            row = {**measure(name, precision, images, args, peaks[precision]), "naive_fp32_fps": naive}
            rows.append(row)

            def cell(key, row=row):
                fps = row.get(f"{key}_fps")
                return f"{fps:6.1f} ({100 * row[f'{key}_peak_fraction']:3.0f}%)" if fps else f"{'-':>13s}"

            print(f"{name:13s} {precision:4s} {row['gflop_per_frame']:7.2f} {naive:6.1f} {cell('plain')} {cell('eager')} "
                  f"{cell('compiled')} {row.get('compile_s', 0):9.1f} {row.get('compile_pays_after_frames') or '-':>10}",
                  flush=True)
    stages = whole_stage(args.stage_dataset, args.backbones, args.stage_episodes) if args.stage else []
    for s in stages:
        print(f"stage featurize@{s['dataset']}-{s['backbone']} at {s['input_size']} px via {s['engine']:5s}: "
              f"{s['frames']} frames in {s['total_s']:.1f} s = {s['stage_fps']:.1f} frames/s whole stage (startup "
              f"{s['startup_s']:.1f} s; featurize {s['embed_s']:.1f} s = {s['embed_fps']:.1f} frames/s, "
              f"{'compiled' if s['compiled'] else 'eager'})", flush=True)
    for ray_row, local_row in zip(stages[::2], stages[1::2]):
        print(f"ray / local, {ray_row['backbone']}: featurize frames/s x{ray_row['embed_fps'] / local_row['embed_fps']:.2f}, "
              f"whole stage x{ray_row['stage_fps'] / local_row['stage_fps']:.2f} (target >= 0.9)")
    name = f"featurize-engines-{isa()}.json" if args.stage_only else f"featurize-{isa()}.json"
    out = Path(args.json or ROOT / "bench" / "results" / name)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"cpu": cpu_model(), "isa": isa(), "threads": torch.get_num_threads(),
                               "torch": torch.__version__, "size": SIZE, "batch": args.batch,
                               "peaks_flops": peaks, "rows": rows, "stage": stages}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
