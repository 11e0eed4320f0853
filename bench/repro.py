"""Cold `dvc repro` of the default pipeline, and each stage's fixed cost, on this machine.

    python bench/repro.py [--rev HEAD] [--json bench/results/repro.json]
    python bench/repro.py --startup-only [--project PATH]

Clones `--rev` of this repository into a scratch folder (no DVC cache: everything runs), runs
`dvc repro` (as `make repro` does: against a private Ray head, for revisions that have one), and
reports the wall time and, from metrics/timing/<stage>.json, every stage's fixed cost (process
start to the end of its imports and params validation) and total time.
`--startup-only` instead times `python stages/<s>.py --help` (imports, then exit) for each
stage script of a project folder: a fixed-cost measure that also works for code that predates
the timing files. The CPU is named in the output: numbers differ from CPU to CPU.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def cpu_name() -> str:
    from dmlram.inference import cpu_model, isa

    return f"{cpu_model()} ({isa()}, {os.cpu_count()} cores)"


def env(project: Path) -> dict:
    return {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}", "DVC_NO_ANALYTICS": "1",
            "PYTHONPATH": str(project / "src")}  # the clone's own code, not the editable install's


def startup(project: Path, repeats: int = 3) -> dict:
    out = {}
    for script in sorted((project / "stages").glob("*.py")):
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            subprocess.run([sys.executable, str(script), "--help"], cwd=project, env=env(project),
                           capture_output=True, check=True)
            times.append(time.perf_counter() - start)
        out[script.stem] = round(min(times), 2)
    return out


def cold_repro(rev: str) -> dict:
    with tempfile.TemporaryDirectory(prefix="dmlram-bench-") as tmp:
        clone = Path(tmp) / "project"
        subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
        subprocess.run(["git", "checkout", "-q", rev], cwd=clone, check=True)
        shared = ROOT.parent / "shared"
        if shared.exists():
            os.symlink(shared, Path(tmp) / "shared")
        # as `make repro` runs it: against one private Ray head, where the revision has one
        ray_head = [sys.executable, "-m", "dmlram.cluster"] if (clone / "src/dmlram/cluster.py").is_file() else []
        start = time.perf_counter()
        subprocess.run([*ray_head, "dvc", "repro"], cwd=clone, env=env(clone), check=True, capture_output=True)
        wall = time.perf_counter() - start
        stages = {}
        for path in sorted((clone / "metrics" / "timing").glob("*.json")):
            t = json.loads(path.read_text())
            stages[t["stage"]] = {k: t[k] for k in ("startup_s", "total_s") if k in t}
        return {"wall_s": round(wall, 1), "stages": stages}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rev", default="HEAD")
    parser.add_argument("--startup-only", action="store_true")
    parser.add_argument("--project", type=Path, default=ROOT)
    parser.add_argument("--json", type=Path, default=ROOT / "bench" / "results" / "repro.json")
    args = parser.parse_args()
    result = {"cpu": cpu_name(), "rev": args.rev}
    print(f"CPU: {result['cpu']}")
    if args.startup_only:
        result["startup_s"] = startup(args.project)
        for stage, seconds in result["startup_s"].items():
            print(f"  {stage:12s} {seconds:5.2f} s  (python stages/{stage}.py --help)")
    else:
        result.update(cold_repro(args.rev))
        print(f"cold dvc repro: {result['wall_s']} s")
        print(f"  {'stage':40s} {'fixed cost':>10s} {'total':>8s}")
        for stage, t in result["stages"].items():
            print(f"  {stage:40s} {t.get('startup_s', float('nan')):9.2f}s {t.get('total_s', float('nan')):7.1f}s")
        fixed = [t["startup_s"] for t in result["stages"].values() if "startup_s" in t]
        if fixed:
            print(f"  fixed cost per stage: median {statistics.median(fixed):.2f} s, max {max(fixed):.2f} s, "
                  f"sum {sum(fixed):.1f} s over {len(fixed)} stages")
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
