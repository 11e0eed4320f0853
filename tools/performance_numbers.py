"""docs/performance.md's table of today's numbers, made from the bench JSON of the cold run whose
outputs and dvc.lock are committed (`python bench/repro.py --json ... --outputs ...`), so that
the page quotes that run and no other.

    python tools/performance_numbers.py            # rewrite the table
    python tools/performance_numbers.py --check    # exit 1 if it differs (tests run this)

The JSON's path is in the block's start marker; the JSON names its CPU and the commit it ran.
"""

import json
import re
import statistics
import sys
from collections import defaultdict
from pathlib import Path

import generated_block

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "performance.md"
START_RE = re.compile(r"<!-- numbers: tools/performance_numbers\.py (\S+) -->")
END = "<!-- /numbers -->"


def run_json() -> Path:
    found = START_RE.search(PAGE.read_text())
    if not found:
        raise SystemExit(f"{PAGE}: no `<!-- numbers: tools/performance_numbers.py <bench json> -->` marker")
    return ROOT / found.group(1)


def table() -> str:
    run = json.loads(run_json().read_text())
    stages = run["stages"]
    families = defaultdict(float)
    for name, t in stages.items():
        families[name.split("@")[0]] += t.get("total_s", 0)
    fixed = [t["startup_s"] for t in stages.values() if "startup_s" in t]
    lines = [f"On {run['cpu']}, commit `{(run.get('commit') or run['rev'])[:12]}` "
             f"(`{run_json().relative_to(ROOT)}`):", "", "| | seconds |", "|---|---|",
             f"| cold `{run['command']}` ({len(stages)} stages, {'empty' if run['fresh_home'] else 'the user'} HOME) | "
             f"**{run['wall_s']}** wall, {run['stages_sum_s']} inside the stages |",
             "| by family (summed over datasets and backbones) | "
             + ", ".join(f"{name} {s:.1f}" for name, s in sorted(families.items(), key=lambda kv: -kv[1])) + " |"]
    if fixed:
        lines.append(f"| each stage's fixed cost (process start to its imports done and params checked) | "
                     f"median {statistics.median(fixed):.2f}, max {max(fixed):.2f} |")
    for done in run.get("after", []):
        lines.append(f"| then `{done['command']}` ({len(done['stages_run'])} stages, exit {done['returncode']}) | "
                     f"**{done['wall_s']}** |")
    return "\n".join(lines)


if __name__ == "__main__":
    start = START_RE.search(PAGE.read_text())
    sys.exit(generated_block.main(__doc__, PAGE, start.group(0) if start else "<!-- numbers -->", END, table,
                                  "tools/performance_numbers.py"))
