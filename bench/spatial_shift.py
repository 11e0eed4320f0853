"""The spatial variant with and without random shift of its maps, offline and in the closed loop:
for each `spatial.shift` (cells) the stage's replicates fitted on the train episodes (early stopping
on val), their test MSE, and replicate 0 (the one the rollout stage runs) from the test episodes' own
starts and the fresh conditions. Reads a project's fetched data (`dvc repro window@D embed_language@D`
first); writes nothing there.

    python bench/spatial_shift.py [--dataset sim_kuka] [--shifts 0 1] [--json bench/results/spatial-shift-<cpu>.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="sim_kuka")
    parser.add_argument("--shifts", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--json", required=True)
    args = parser.parse_args()

    import torch

    from dmlram.analysis.rollout.closed_loop import initial_conditions, run_rollouts
    from dmlram.analysis.rollout.policies import ModelPolicy
    from dmlram.core import layout
    from dmlram.core.params import load_params, replicate_seed
    from dmlram.data.contract import read_index
    from dmlram.data.windows import read_norm, read_windows
    from dmlram.features.maps import MapEmbedder
    from dmlram.models.spatial import Maps, SpatialModel, SpatialPolicy, dataset_maps

    params = load_params()
    d = args.dataset
    cfg = params.dataset(d)
    b = params.spatial.backbone
    embedder = MapEmbedder(b, params.image.weights_for(b), read_index(layout.raw_dir(d))["image_shape"][:2], params.seed)
    maps = Maps(dataset_maps(layout.raw_dir(d), embedder))
    windows = read_windows(layout.windows_dir(d))
    train, val, test = (np.flatnonzero(windows.mask(s)) for s in ("train", "val", "test"))
    conditions = initial_conditions(cfg, layout.raw_dir(d), layout.windows_dir(d), params.rollout.fresh_conditions)
    out = {"dataset": d, "cpu": platform.processor() or platform.machine(),
           "commit": subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip(),
           "spatial": params.spatial.model_dump(), "runs": []}
    for shift in args.shifts:
        hp = params.spatial.model_copy(update={"shift": shift})
        row = {"shift": shift, "replicates": []}
        start = time.perf_counter()
        for r in range(params.seeds):
            torch.set_num_threads(2)
            model = SpatialModel(maps, windows, hp, None)
            fitted = model.fit(train, val, replicate_seed(params.seed, r))
            pred = model.predict(fitted, test)
            row["replicates"].append({"epochs": len(fitted.history), "best_val": fitted.best_val,
                                      "test_mse": float(np.mean((pred - windows.target[test]) ** 2))})
            if r == 0:
                first = fitted
        row["fit_s"] = round(time.perf_counter() - start, 1)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "spatial.safetensors"
            first.model.save(path, {"maps": embedder.describe()})
            policy = ModelPolicy(SpatialPolicy.from_files(path, read_norm(layout.windows_dir(d)), embedder=embedder))
            torch.set_num_threads(1)  # as the rollout stage
            start = time.perf_counter()
            for key, episodes in conditions.items():
                results, _, _ = run_rollouts(cfg, episodes, {"spatial": policy}, film_policy=None)
                row[key] = sum(r["success"] for r in results["spatial"])
                row[f"{key}_n"] = len(results["spatial"])
            row["rollout_s"] = round(time.perf_counter() - start, 1)
        print(json.dumps(row), flush=True)
        out["runs"].append(row)
    Path(args.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
