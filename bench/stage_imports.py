"""How much of each stage's time is importing libraries: every stage of a built project run once
more, as dvc.lock records its command, under `python -X importtime`.

    python bench/stage_imports.py PROJECT [--json bench/results/stage-imports.json]

PROJECT is a scratch project after `dvc repro` (`bench/repro.py --keep-project`, or the tests'
tiny project): the stages re-write their outputs there. Reports, per stage, its wall time, the
seconds its imports took (every module, those imported inside functions included; importtime's
own overhead inflates them by a few per cent) and the heaviest libraries among them, and the
totals. It measures what a smaller config cannot remove: a stage that does little work still
pays its imports, and DVC's bookkeeping beside it (bench/repro.py's wall minus the stages' sum).
"""

import argparse
import subprocess
import sys
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from repro import cpu_name, env, report  # noqa: E402

LIBRARIES = ("torch", "torch._dynamo", "torchvision", "timm", "sklearn", "skops.io", "scipy.stats", "pandas",
             "pyarrow.dataset", "matplotlib.pyplot", "sentence_transformers", "transformers", "tensorflow", "dvclive")


def imports_of(stderr: str) -> tuple[float, dict[str, float]]:
    """(seconds of the top-level imports, {library: its cumulative seconds}) from importtime's lines."""
    total, libraries = 0.0, {}
    for line in stderr.splitlines():
        if not line.startswith("import time:") or "self [us]" in line:
            continue
        _, cumulative, name = line[len("import time:"):].split("|")
        seconds = int(cumulative) / 1e6
        if not name[1:].startswith(" "):  # depth 0: a module the script itself (or a function of it) imported
            total += seconds
        if name.strip() in LIBRARIES:
            libraries.setdefault(name.strip(), round(seconds, 2))
    return total, libraries


def measure(project: Path) -> dict:
    stages = {}
    for name, stage in yaml.safe_load((project / "dvc.lock").read_text())["stages"].items():
        cmd = stage["cmd"].split()
        if cmd[0] != "python":  # every stage of dvc.yaml is `python stages/X.py ARGS`
            raise SystemExit(f"{project / 'dvc.lock'}: stage {name} runs `{stage['cmd']}`, not a `python stages/X.py` script")
        start = time.perf_counter()
        done = subprocess.run([sys.executable, "-X", "importtime", *cmd[1:]], cwd=project, env=env(project),
                              capture_output=True, text=True)
        wall = time.perf_counter() - start
        if done.returncode != 0:
            raise SystemExit(f"{name} failed ({done.returncode}): {done.stderr[-2000:]}")
        seconds, libraries = imports_of(done.stderr)
        stages[name] = {"wall_s": round(wall, 2), "imports_s": round(seconds, 2), "libraries_s": libraries}
        print(f"{name:40s} {wall:6.1f} s, imports {seconds:5.1f} s", file=sys.stderr)
    wall = sum(s["wall_s"] for s in stages.values())
    imports = sum(s["imports_s"] for s in stages.values())
    return {"cpu": cpu_name(), "project": str(project), "stages": stages,
            "total": {"stages": len(stages), "wall_s": round(wall, 1), "imports_s": round(imports, 1),
                      "imports_share": round(imports / wall, 3)}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("project", type=Path)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    started = time.perf_counter()
    report(measure(args.project.resolve()), started, args.json)


if __name__ == "__main__":
    main()
