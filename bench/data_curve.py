"""Closed-loop success against the number of demonstrations (issue: "data that teaches").

    python bench/data_curve.py [--episodes 120 240] [--datasets sim_kuka sim_bridge]
                               [--stage rollout_baselines|rollout] [--json PATH]

For each dataset and episode count, clones HEAD into a scratch folder, sets `data.<D>.episodes`
(the held-out fraction stays window.test_fraction, so the test split grows with it), keeps one
training replicate (`seeds: 1`: replicate 0, the one the closed loop plays, is the same model
as with more seeds) and only the models the closed loop plays (the headline backbone, late and
late_language), runs `dvc repro <stage>@<D>` with an empty HOME and reports every policy's
successes on the `rollout.fresh_conditions` fresh conditions (the same conditions whatever the count). `rollout_baselines`
(the default: minutes) rolls out the policies that read no frame (the privileged control, the
state model, the scripted ones); `rollout` adds the image policies and the spatial variant, whose
training grows with the episodes (~4 min a scene at 60). The default's 60-episode numbers are in
metrics/rollouts/. Numbers depend on the CPU (named in the output).
"""

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
from repro import cpu_name, env  # noqa: E402


def successes(rows: dict) -> dict:
    """{policy: {successes, of, outcomes}} from a set's per-episode rows."""
    return {name: {"successes": sum(r["success"] for r in rs), "of": len(rs),
                   **({"outcomes": {k: sum(r["outcome"] == k for r in rs) for k in ("named", "other", "nothing")}}
                      if rs and "outcome" in rs[0] else {})} for name, rs in rows.items()}


def run_one(dataset: str, episodes: int, stage: str) -> dict:
    with tempfile.TemporaryDirectory(prefix="dmlram-curve-") as tmp:
        clone, home = Path(tmp) / "project", Path(tmp) / "home"
        home.mkdir()
        subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
        params = yaml.safe_load((clone / "params.yaml").read_text())
        params["datasets"] = [dataset]
        params["data"][dataset]["episodes"] = episodes
        params["seeds"] = 1
        params["image"]["compare"] = [params["image"]["backbone"]]
        params["state"]["compare"] = [params["state"]["regressor"]]
        params["fusion"]["compare"] = ["late", "late_language"]
        (clone / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
        start = time.perf_counter()
        run = subprocess.run(["dvc", "repro", f"{stage}@{dataset}"], cwd=clone, env=env(clone, home),
                             capture_output=True, text=True)
        if run.returncode:
            raise SystemExit(f"{dataset} with {episodes} episodes failed:\n{run.stderr[-3000:]}")
        out = {"dataset": dataset, "episodes": episodes, "stage": stage, "wall_s": round(time.perf_counter() - start, 1)}
        if stage == "rollout_baselines":
            rows = json.loads((clone / f"data/rollouts/{dataset}/baselines.json").read_text())
            return {**out, **{key: successes(rows[key]) for key in ("test_episodes", "fresh_conditions", "fresh_swapped")
                              if key in rows}}
        result = json.loads((clone / f"metrics/rollouts/{dataset}.json").read_text())[dataset]
        return {**out, **{key: {name: {"successes": b["successes"], "of": b["episodes"],
                                       **({"outcomes": b["outcomes"]} if "outcomes" in b else {})}
                                for name, b in result[key].items()} for key in result["sets"]}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, nargs="+", default=[120, 240])
    parser.add_argument("--datasets", nargs="+", default=["sim_kuka", "sim_bridge"])
    parser.add_argument("--stage", choices=["rollout_baselines", "rollout"], default="rollout_baselines")
    parser.add_argument("--json", type=Path, default=ROOT / "bench" / "results" / "data-curve.json")
    args = parser.parse_args()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    runs = []
    for d in args.datasets:
        for n in args.episodes:
            runs.append(run_one(d, n, args.stage))
            print(json.dumps(runs[-1]), flush=True)
    out = {"cpu": cpu_name(), "commit": commit, "command": " ".join(["python", "bench/data_curve.py", *sys.argv[1:]]),
           "runs": runs}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
