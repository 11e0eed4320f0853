"""How the pipeline's time and memory grow with the data: `dvc repro` of a scratch project at N
and k*N simulated episodes (small images, one backbone and one regressor), with the peak
memory of each stage's whole process tree measured as PSS, not RSS, so memory shared between
processes (shared libraries, Ray's object store) counts once. As `make repro` does, the stages
run in-process by default; with `--engine ray` each run has its own private Ray head, whose
processes (head, raylet, the stage's workers and actors) are counted with the stage that runs
while they do (stages run one at a time, so that is their owner).

Targets (issue 11): peak memory at 4N <= 1.25x that at N; time at 4N <= 4.5x.

    python bench/scale.py [--episodes 24] [--factor 4] [--backbone resnet] [--regressor sgd] [--engine local|ray]
                          [--json bench/results/scale-<isa>.json] [--plot plots/scale.png]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil
import yaml

ROOT = Path(__file__).resolve().parents[1]
# the stages' `python` and `dvc` are this interpreter's (the project's venv); each stage is a
# process of its own, so its process tree holds all its memory
ENV = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
       "DVC_NO_ANALYTICS": "1"}


def project_params(episodes: int, args) -> dict:
    p = yaml.safe_load((ROOT / "params.yaml").read_text())
    p["datasets"] = ["scale"]
    p["data"] = {"on_bad_episode": "drop",
                 "scale": {"source": "sim", "scene": "bridge", "episodes": episodes, "max_steps": args.steps,
                           "image_size": args.image_size, "action_noise": 0.1, "seed": 0, "camera": "moving"}}
    p["image"].update({"compare": [args.backbone], "backbone": args.backbone, "weights": "random",
                       "input_size": args.image_size, "precision": "fp32", "device": "cpu"})
    p["state"].update({"compare": [args.regressor], "regressor": args.regressor})
    p["window"]["folds"] = 3
    return p


def ray_pss(head) -> int:
    """PSS in bytes of this run's Ray processes (its private head's; none without one)."""
    from dmlram.core.cluster import head_processes

    if head is None:
        return 0
    total = 0
    for proc in head_processes(head):
        try:
            total += proc.memory_full_info().pss
        except psutil.Error:
            continue
    return total


def tree_pss(root: psutil.Process, head) -> dict[str, int]:
    """PSS in bytes of every stage process under `root` (with its own children, and the Ray
    processes alive meanwhile), by stage name."""
    by_stage: dict[str, int] = {}
    try:
        procs = root.children(recursive=True)
    except psutil.Error:
        return by_stage
    for proc in procs:
        try:
            cmd = proc.cmdline()
            script = next((c for c in cmd if c.startswith("stages/") and c.endswith(".py")), None)
            if script is None:
                continue
            name = Path(script).stem + "@" + "-".join(c for c in cmd[cmd.index(script) + 1:] if not c.startswith("-"))
            total = proc.memory_full_info().pss
            for child in proc.children(recursive=True):
                try:
                    total += child.memory_full_info().pss
                except psutil.Error:
                    pass
            by_stage[name] = max(by_stage.get(name, 0), total + ray_pss(head))
        except (psutil.Error, ValueError):
            continue
    return by_stage


def repro(episodes: int, args) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        repo = Path(tmp)
        for name in ("stages", "src", "reference"):
            shutil.copytree(ROOT / name, repo / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        for name in ("dvc.yaml", ".gitignore"):
            shutil.copy(ROOT / name, repo)
        (repo / "params.yaml").write_text(yaml.safe_dump(project_params(episodes, args), sort_keys=False))
        setup = ("git init -q && git config user.email b@b && git config user.name b && dvc init -q && "
                 "dvc config core.analytics false && git add -A && git commit -qm init")
        subprocess.run(setup, shell=True, cwd=repo, check=True, capture_output=True, env=ENV)
        peaks: dict[str, int] = {}
        from dmlram.core.cluster import private_head

        start = time.perf_counter()
        with private_head() if args.engine == "ray" else contextlib.nullcontext() as head:
            ray_start_s = time.perf_counter() - start
            env = head.environ(ENV) if head else {k: v for k, v in ENV.items() if k != "RAY_ADDRESS"}
            proc = subprocess.Popen(["dvc", "repro"], cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    env={**env, "DMLRAM_ENGINE": args.engine})
            done = threading.Event()

            def sample() -> None:
                root = psutil.Process(proc.pid)
                while not done.is_set():
                    for stage, pss in tree_pss(root, head).items():
                        peaks[stage] = max(peaks.get(stage, 0), pss)
                    time.sleep(args.interval)

            sampler = threading.Thread(target=sample, daemon=True)
            sampler.start()
            err, _ = proc.communicate()
            done.set()
            sampler.join()
        wall = time.perf_counter() - start
        if proc.returncode:
            errors = [line for line in err.decode().splitlines() if "error" in line.lower()]
            raise SystemExit(f"dvc repro at {episodes} episodes failed:\n" + "\n".join(errors[-10:]))
        steps = json.loads((repo / "data/raw/scale/meta.json").read_text())["steps"]
        stages = {}
        for path in sorted((repo / "metrics/timing").glob("*.json")):
            t = json.loads(path.read_text())
            stages[t["stage"]] = {"total_s": t["total_s"], "peak_pss_mib": round(peaks.get(t["stage"], 0) / 2**20, 1)}
    return {"episodes": episodes, "engine": args.engine, "steps": steps, "wall_s": round(wall, 1),
            "ray_start_s": round(ray_start_s, 1), "stages": stages,
            "peak_pss_mib": max(s["peak_pss_mib"] for s in stages.values())}


def plot(runs: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    eps = [r["episodes"] for r in runs]
    fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(10, 3.8))
    ax_t.plot(eps, [r["wall_s"] for r in runs], "o-", label="dvc repro (wall)")
    ax_t.plot(eps, [runs[0]["wall_s"] * e / eps[0] for e in eps], ":", color="gray", label="linear in episodes")
    ax_t.set(xlabel="episodes", ylabel="seconds", title="time")
    ax_m.plot(eps, [r["peak_pss_mib"] for r in runs], "o-", label="peak over stages")
    for stage in runs[0]["stages"]:
        ax_m.plot(eps, [r["stages"].get(stage, {}).get("peak_pss_mib", 0) for r in runs], "-", alpha=0.4, linewidth=1)
    ax_m.set(xlabel="episodes", ylabel="MiB (PSS of the stage's process tree)", title="memory (thin: each stage)")
    for ax in (ax_t, ax_m):
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def main() -> None:
    from dmlram.features.inference import cpu_model, isa

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=24)
    parser.add_argument("--factor", type=int, default=4)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--image-size", type=int, default=32)
    parser.add_argument("--backbone", default="resnet")
    parser.add_argument("--regressor", default="sgd")
    parser.add_argument("--engine", choices=["local", "ray"], default="local", help="local: as `make repro` on one machine")
    parser.add_argument("--interval", type=float, default=0.2, help="seconds between memory samples")
    parser.add_argument("--json", help=f"default: bench/results/scale-{isa()}.json")
    parser.add_argument("--plot", default=str(ROOT / "plots" / "scale.png"))
    args = parser.parse_args()
    runs = [repro(n, args) for n in (args.episodes, args.factor * args.episodes)]
    small, big = runs
    print(f"{cpu_model()} ({isa()}); {args.backbone} + {args.regressor}, {args.image_size} px")
    print(f"{'stage':34s} " + " ".join(f"{r['episodes']:>5d} ep: s / MiB" for r in runs))
    for stage in small["stages"]:
        cells = [f"{r['stages'][stage]['total_s']:7.1f} / {r['stages'][stage]['peak_pss_mib']:6.0f}" for r in runs]
        print(f"{stage:34s} " + "   ".join(cells))
    t_ratio, m_ratio = big["wall_s"] / small["wall_s"], big["peak_pss_mib"] / small["peak_pss_mib"]
    print(f"whole repro: {small['wall_s']:.0f} s -> {big['wall_s']:.0f} s (x{t_ratio:.2f}, target <= 4.5); "
          f"peak PSS {small['peak_pss_mib']:.0f} -> {big['peak_pss_mib']:.0f} MiB (x{m_ratio:.2f}, target <= 1.25)")
    out = Path(args.json or ROOT / "bench" / "results" / f"scale-{isa()}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"cpu": cpu_model(), "isa": isa(), "args": vars(args), "runs": runs,
                               "time_ratio": t_ratio, "memory_ratio": m_ratio}, indent=2))
    plot(runs, Path(args.plot))
    print(f"wrote {out} and {args.plot}")


if __name__ == "__main__":
    main()
