"""The compute floor of a finished run: what its work would take at this CPU's measured peak.

    python bench/floor.py bench/results/repro.json [--timings DIR] [--rollouts DIR] [--json FILE]

For each featurize stage: its frames x the backbone's GFLOP per frame (torch's count, at the
stage's input size) at the matmul peak measured now, in the precision the stage ran (bf16 where
the CPU has AMX or AVX512-BF16, else fp32), on every core. The simulator's floor is its measured
time, spread over the cores: fetch (render and physics of every recorded step) and the
rollouts' scripted policy (one world per episode, physics only), once per policy that stepped
that set's worlds (counted in the run's metrics/rollouts). The
training stages' FLOPs (heads of a few hundred thousand weights, forests) are left out of the
floor: it is the floor of the hot paths, and the ratio says how far the run is above it. The
run's JSON (bench/repro.py) gives the wall and the stages' times; params.yaml the sizes.
"""

import argparse
import json
import os
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from dmlram.core.params import load_params  # noqa: E402
from dmlram.features.embedder import Embedder  # noqa: E402
from dmlram.features.inference import isa  # noqa: E402
from featurize import matmul_peak  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="bench/repro.py's JSON of a cold run")
    parser.add_argument("--timings", type=Path, help="that run's metrics/timing folder (default: bench's --outputs copy)")
    parser.add_argument("--rollouts", type=Path, help="that run's metrics/rollouts folder (default: beside --timings)")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    run = json.loads(args.run.read_text())
    timing_dir = args.timings or Path("/tmp/outs-final/metrics/timing")
    params = load_params(ROOT / "params.yaml")
    cores = os.cpu_count() or 1
    precision = "bf16" if isa() in ("amx", "avx512_bf16") else "fp32"
    peak = matmul_peak(torch.bfloat16 if precision == "bf16" else torch.float32) * cores / max(1, torch.get_num_threads())
    rows, floor = [], 0.0
    gflop = {}
    for path in sorted(timing_dir.glob("featurize@*.json")):
        t = json.loads(path.read_text())
        _, backbone = t["stage"].split("@", 1)[1].split("-", 1)
        if backbone not in gflop:
            size = params.image.input_size_for(backbone)
            gflop[backbone] = Embedder(backbone, "random", size, "fp32", "cpu", seed=0).gflop_per_frame()
        seconds = t["frames"] * gflop[backbone] * 1e9 / peak
        rows.append({"stage": t["stage"], "frames": t["frames"], "gflop_per_frame": round(gflop[backbone], 3),
                     "floor_s": round(seconds, 2), "took_s": t["total_s"]})
        floor += seconds
    sim = sum(json.loads(p.read_text())["total_s"] for p in timing_dir.glob("fetch@*.json")) / cores
    scripted = 0.0
    rollouts_dir = args.rollouts or timing_dir.parent / "rollouts"
    for path in timing_dir.glob("rollout_baselines@*.json"):
        t = json.loads(path.read_text())
        d = t["stage"].split("@", 1)[1]
        result = json.loads((rollouts_dir / f"{d}.json").read_text())[d]
        for key, seconds in t.get("rollout_s", {}).items():
            if "scripted" not in seconds or key not in result:
                continue
            # the scripted policy's own world-steps (physics, no frame) once per policy that stepped this set's worlds
            policies = [name for name, block in result[key].items() if isinstance(block, dict) and "per_episode" in block]
            scripted += seconds["scripted"] * len(policies) / cores
    out = {"cpu": run.get("cpu"), "precision": precision, "cores": cores, "matmul_peak_gflops": round(peak / 1e9, 1),
           "featurize_floor_s": round(floor, 1), "simulator_floor_s": round(sim + scripted, 1),
           "floor_s": round(floor + sim + scripted, 1), "wall_s": run["wall_s"],
           "ratio": round(run["wall_s"] / (floor + sim + scripted), 2), "featurize": rows}
    print(f"{out['cpu']}: matmul peak {out['matmul_peak_gflops']} GFLOP/s ({precision}, {cores} cores)")
    print(f"floor: featurize {out['featurize_floor_s']} s + simulator {out['simulator_floor_s']} s = {out['floor_s']} s; "
          f"the run took {out['wall_s']} s: {out['ratio']}x its floor")
    for r in rows:
        print(f"  {r['stage']:46s} {r['frames']:5d} frames x {r['gflop_per_frame']:6.2f} GFLOP: "
              f"floor {r['floor_s']:5.2f} s, took {r['took_s']:5.1f} s")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
