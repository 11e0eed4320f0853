"""Cold `dvc repro` of the default pipeline, and each stage's fixed cost, on this machine.

    python bench/repro.py [--rev HEAD] [--json bench/results/repro.json] [--outputs DIR]
    python bench/repro.py --startup-only [--project PATH]

Clones `--rev` of this repository into a scratch folder (no DVC cache), runs `dvc repro --force`
(every stage, including those whose outputs git holds) as that revision's `make repro` does
(against a private Ray head where its Makefile starts one) with HOME a new empty directory, as on
a fresh machine (`--keep-home` keeps yours), and reports the wall time and, from
metrics/timing/<stage>.json, every stage's fixed cost (the start of its command to the end of its
imports and params validation) and total time.
`--startup-only` instead times `stages/<s>.py --help` (imports, then exit) for each stage script
of a project folder, in a process of its own as dvc.yaml runs it: a fixed-cost measure that also
works for code that predates the timing files. The CPU is named in the output: numbers differ from CPU to CPU.
"""

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def cpu_name() -> str:
    from dmlram.features.inference import cpu_model, isa

    return f"{cpu_model()} ({isa()}, {os.cpu_count()} cores)"


def report(result: dict, started: float, path: Path | None) -> None:
    """A bench's result with its seconds since `started` (time.perf_counter): printed, and written
    to `path` when given."""
    result["seconds"] = round(time.perf_counter() - started, 1)
    text = json.dumps(result, indent=2) + "\n"
    print(text)
    if path:
        path.write_text(text)


def env(project: Path, home: Path | None = None) -> dict:
    base = {k: v for k, v in os.environ.items() if not k.startswith("RAY_") and k != "DMLRAM_ENGINE"}
    fresh = {"HOME": str(home), "XDG_CACHE_HOME": str(home / ".cache"), "XDG_CONFIG_HOME": str(home / ".config"),
             "DVC_SITE_CACHE_DIR": str(home / ".cache" / "dvc-site"),
             "TORCHINDUCTOR_CACHE_DIR": str(home / ".cache" / "inductor"),
             # an empty HOME has no git identity, which `dvc exp run` needs for its commits
             **{f"GIT_{who}_{what}": value for who in ("AUTHOR", "COMMITTER")
                for what, value in (("NAME", "bench"), ("EMAIL", "bench@localhost"))}} if home else {}
    return {**base, **fresh, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}", "DVC_NO_ANALYTICS": "1",
            "PYTHONPATH": str(project / "src")}  # the clone's own code, not the editable install's


def repro_command(clone: Path) -> list[str]:
    """`dvc repro` as the revision's `make repro` runs it: through `python -m dmlram.cluster` (a
    private Ray head) where its Makefile does that, plain otherwise."""
    makefile = clone / "Makefile"
    recipe = makefile.read_text().split("\nrepro:", 1)[-1].split("\n\n", 1)[0] if makefile.is_file() else ""
    wrapper = re.search(r"-m (dmlram(?:\.core)?\.cluster)\b", recipe)  # the module moved into core/
    # --force: every stage runs. Without it a clone of a revision whose dvc.lock is current would
    # skip the stages whose outputs are all tracked in git (evaluate, plot, rollout, explain), as
    # soon as the cached stages before them reproduce their outputs byte for byte
    return [sys.executable, "-m", wrapper.group(1), "dvc", "repro", "--force"] if wrapper else ["dvc", "repro", "--force"]


def startup(project: Path, repeats: int = 3) -> dict:
    """{stage script: best wall seconds of `python stages/X.py --help`} (imports, no work)."""
    def best(cmd: list[str]) -> float:
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            subprocess.run(cmd, cwd=project, env=env(project), capture_output=True, check=True)
            times.append(time.perf_counter() - start)
        return round(min(times), 2)

    return {script.stem: best([sys.executable, str(script), "--help"])
            for script in sorted((project / "stages").glob("*.py"))}


OUTPUTS = ("dvc.lock", "metrics", "plots", "dvclive")  # what a revision commits of its outputs


def cold_repro(rev: str, keep_home: bool = False, outputs: Path | None = None, after: list[str] = (),
               keep_project: Path | None = None) -> dict:
    with tempfile.TemporaryDirectory(prefix="dmlram-bench-") as tmp:
        clone = Path(tmp) / "project"
        subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True)
        subprocess.run(["git", "checkout", "-q", rev], cwd=clone, check=True)
        home = None if keep_home else Path(tmp) / "home"
        if home:
            home.mkdir()
        cmd = repro_command(clone)
        start = time.perf_counter()
        run = subprocess.run(cmd, cwd=clone, env=env(clone, home), capture_output=True, text=True)
        if run.returncode:
            raise SystemExit(f"`{' '.join(cmd)}` failed at {rev}:\n{run.stderr[-3000:]}")
        wall = time.perf_counter() - start
        if outputs is not None:  # the run's committed outputs, e.g. to commit them
            import shutil

            outputs.mkdir(parents=True, exist_ok=True)
            for name in OUTPUTS:
                source, target = clone / name, outputs / name
                shutil.rmtree(target, ignore_errors=True)
                (shutil.copytree if source.is_dir() else shutil.copy2)(source, target)
        result = {"wall_s": round(wall, 1), "command": " ".join(Path(c).name for c in cmd),
                  "fresh_home": home is not None, "stages": stage_timings(clone)}
        if after:  # as a user after `make repro` on a clone: the results committed, then each command
            commit = "git add -A && git commit -q --allow-empty -m 'cold run'"
            subprocess.run(commit, shell=True, cwd=clone, env=env(clone, home), check=True, capture_output=True)
            result["after"] = [timed(command, clone, env(clone, home)) for command in after]
        if keep_project is not None:  # the run's project, its data included, to study after the run
            import shutil

            shutil.move(str(clone), str(keep_project))
        return result


def timed(command: str, project: Path, environ: dict) -> dict:
    """Wall seconds of a shell command in the project, the stages it ran and its output's length."""
    start = time.perf_counter()
    run = subprocess.run(command, shell=True, cwd=project, env=environ, capture_output=True, text=True)
    wall = round(time.perf_counter() - start, 1)
    ran = sorted(set(re.findall(r"Running stage '([^']+)'", run.stdout + run.stderr)))
    return {"command": command, "wall_s": wall, "returncode": run.returncode, "stages_run": ran,
            "stdout_lines": len(run.stdout.strip().splitlines()), "stdout": run.stdout[-6000:],
            "stderr": run.stderr[-3000:]}


def stage_timings(project: Path) -> dict:
    """{stage: its fixed cost and total} from metrics/timing/, for the stages of the project's
    pipeline only (`dvc stage list`): a timing file of a stage the pipeline no longer has (say a
    backbone dropped from image.compare) is still in git, and would be counted as if it had run."""
    listed = subprocess.run(["dvc", "stage", "list", "--name-only"], cwd=project, env=env(project),
                            capture_output=True, text=True, check=True).stdout.split()
    stages = {}
    for path in sorted((project / "metrics" / "timing").glob("*.json")):
        t = json.loads(path.read_text())
        if t["stage"] in listed:
            stages[t["stage"]] = {k: t[k] for k in ("startup_s", "total_s") if k in t}
    return stages


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rev", default="HEAD")
    parser.add_argument("--startup-only", action="store_true")
    parser.add_argument("--keep-home", action="store_true", help="run with your HOME (default: a new empty one)")
    parser.add_argument("--project", type=Path, default=ROOT)
    parser.add_argument("--json", type=Path, default=ROOT / "bench" / "results" / "repro.json")
    parser.add_argument("--outputs", type=Path, help="copy the run's dvc.lock, metrics/, plots/ and dvclive/ here")
    parser.add_argument("--keep-project", type=Path, help="move the run's project (its data too) here when it is done")
    parser.add_argument("--after", action="append", default=[], metavar="CMD",
                        help="then, with the results committed, time this command (repeatable), e.g. "
                             "'dvc exp run -S image.backbone=vit'")
    args = parser.parse_args()
    if args.keep_project is not None and args.keep_project.exists():
        raise SystemExit(f"--keep-project {args.keep_project}: it exists; name a new folder for the run's project")
    commit = subprocess.run(["git", "rev-parse", args.rev], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    result = {"cpu": cpu_name(), "rev": args.rev, "commit": commit or None}  # the commit, not a name that moves
    print(f"CPU: {result['cpu']}")
    if args.startup_only:
        result["startup_s"] = startup(args.project)
        print(f"  {'stage':16s} {'fixed cost':>10s}  (wall of `python stages/X.py --help`)")
        for stage, seconds in result["startup_s"].items():
            print(f"  {stage:16s} {seconds:9.2f}s")
    else:
        result.update(cold_repro(args.rev, args.keep_home, args.outputs, args.after, args.keep_project))
        total = sum(t.get("total_s", 0) for t in result["stages"].values())
        result["stages_sum_s"] = round(total, 1)
        print(f"cold dvc repro: {result['wall_s']} s wall, {total:.1f} s inside the stages ({result['command']}, "
              f"{'empty' if result['fresh_home'] else 'your'} HOME)")
        slowest = sorted(result["stages"].items(), key=lambda kv: -kv[1].get("total_s", 0))[:10]
        print("  slowest: " + ", ".join(f"{k} {v.get('total_s', 0):.1f}s" for k, v in slowest))
        print(f"  {'stage':40s} {'fixed cost':>10s} {'total':>8s}")
        for stage, t in result["stages"].items():
            print(f"  {stage:40s} {t.get('startup_s', float('nan')):9.2f}s {t.get('total_s', float('nan')):7.1f}s")
        for done in result.get("after", []):
            print(f"then `{done['command']}`: {done['wall_s']} s (exit {done['returncode']}), "
                  f"{len(done['stages_run'])} stage(s) ran: {', '.join(done['stages_run'])}; {done['stdout_lines']} lines out")
        fixed = [t["startup_s"] for t in result["stages"].values() if "startup_s" in t]
        if fixed:
            print(f"  fixed cost per stage: median {statistics.median(fixed):.2f} s, max {max(fixed):.2f} s, "
                  f"sum {sum(fixed):.1f} s over {len(fixed)} stages")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
