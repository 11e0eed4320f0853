"""What the frozen embeddings carry about the arm: linear probes from each backbone's frame
embeddings to the end-effector position, the gripper opening and the recorded action, fitted on
the train episodes and scored (R^2) on the held-out test episodes, beside the same probe fitted
and scored within the train episodes (a random half of their frames). A probe that is good
within episodes but poor across them says the features see something that changes from episode
to episode (e.g. the camera) more than the arm.

    python bench/probe.py [--project .] [--json bench/results/probe.json]

Reads a project's pipeline outputs (data/raw, data/windows, data/features; run `dvc repro`
first). Trains nothing of the pipeline and writes nothing it reads.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TARGETS = {"ee_x": "state", "ee_y": "state", "ee_z": "state", "gripper_opening": "state",
           "dx": "action", "dy": "action", "dz": "action", "gripper": "action"}


def r2(y: np.ndarray, pred: np.ndarray) -> float:
    return float(1 - ((y - pred) ** 2).sum() / max(((y - y.mean()) ** 2).sum(), 1e-12))


def probe(x_train, y_train, x_test, y_test) -> list[float]:
    """R^2 per target of a ridge probe (alpha from 0.1 to 1e6 by leave-one-out on train) on
    features standardised with train statistics, each std floored at a tenth of the median (as
    the models' own standardiser: a near-constant column, e.g. a dead unit, would otherwise blow
    up on new frames)."""
    from sklearn.linear_model import RidgeCV

    mean, std = x_train.mean(0), x_train.std(0)
    std = np.maximum(std, 0.1 * max(float(np.median(std)), 1e-8))
    model = RidgeCV(alphas=np.logspace(-1, 6, 15)).fit((x_train - mean) / std, y_train)
    pred = model.predict((x_test - mean) / std)
    return [r2(y_test[:, j], pred[:, j]) for j in range(y_test.shape[1])]


def dataset_probes(project: Path, dataset: str) -> dict:
    from dmlram.data.contract import read_steps, vectors
    from dmlram.data.features import read_features
    from dmlram.data.windows import read_window_columns

    steps, meta = read_steps(project / "data/raw" / dataset, columns=["episode", "step", "state", "action"])
    state, action = vectors(steps, "state"), vectors(steps, "action")
    columns = np.concatenate([state[:, [meta["state_names"].index(n) for n, k in TARGETS.items() if k == "state"]],
                              action[:, [meta["action_names"].index(n) for n, k in TARGETS.items() if k == "action"]]], 1)
    windows = read_window_columns(project / "data/windows" / dataset, ["episode", "split"]).to_pandas()
    split_of = windows.groupby("episode")["split"].first()
    episode = steps["episode"].to_numpy()
    split = split_of.reindex(episode).to_numpy()
    out = {"episodes": {s: int((split_of == s).sum()) for s in ("train", "val", "test")}, "backbones": {}}
    for folder in sorted((project / "data/features" / dataset).iterdir()):
        if not folder.is_dir() or ".tmp-" in folder.name:
            continue
        emb, info, keys = read_features(folder)
        if not (np.array_equal(keys[:, 0], episode) and np.array_equal(keys[:, 1], steps["step"].to_numpy())):
            raise SystemExit(f"{folder}: its frames are not the raw steps' (run `dvc repro`)")
        train, test = split == "train", split == "test"
        rng = np.random.default_rng(0)
        half = rng.random(len(emb)) < 0.5  # within the train episodes: a random half of their frames
        across = probe(emb[train], columns[train], emb[test], columns[test])
        within = probe(emb[train & half], columns[train & half], emb[train & ~half], columns[train & ~half])
        out["backbones"][folder.name] = {
            "weights": info.get("weights_used"), "input_size": info.get("input_size"),
            "r2_test_episodes": dict(zip(TARGETS, np.round(across, 3).tolist())),
            "r2_within_train_episodes": dict(zip(TARGETS, np.round(within, 3).tolist())),
        }
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--project", type=Path, default=ROOT)
    parser.add_argument("--datasets", nargs="+", default=["sim_kuka", "sim_bridge"])
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    from dmlram.features.inference import cpu_model, isa

    result = {"cpu": f"{cpu_model()} ({isa()})", "datasets": {d: dataset_probes(args.project, d) for d in args.datasets}}
    for d, r in result["datasets"].items():
        print(f"{d} (episodes {r['episodes']}): R^2 on test episodes | within train episodes")
        for b, v in r["backbones"].items():
            cells = "  ".join(f"{t} {v['r2_test_episodes'][t]:+.2f}|{v['r2_within_train_episodes'][t]:+.2f}" for t in TARGETS)
            print(f"  {b:22s} ({v['weights']}, {v['input_size']} px)  {cells}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
