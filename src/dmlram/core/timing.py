"""Per-stage timings, written to metrics/timing/<stage>.json (DVC `cache: false`).

Wall times vary run to run; kept out of the cached data files they leave those byte-identical
when the numbers are, so DVC skips the stages downstream.
`startup_s` is the stage's fixed cost: process start (the OS's record of it) to the moment
its imports are done and params are validated, i.e. before the first real work.
"""

from __future__ import annotations

import functools
import sys
import time
from pathlib import Path

_record: dict = {}


@functools.cache  # read once: each reading of /proc/uptime moves by its 10 ms resolution
def process_start() -> float:
    """When this process started (epoch s). On Linux from /proc, to the kernel's clock tick
    (10 ms): psutil's create_time adds the start's age to the boot time rounded to a whole second,
    off by up to 1 s. Elsewhere (macOS) psutil's, which is exact there."""
    import os

    try:
        with open("/proc/self/stat") as f:
            ticks = int(f.read().rsplit(")", 1)[1].split()[19])  # field 22, starttime
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return time.time() - (uptime - ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):  # no /proc: not Linux
        import psutil

        return psutil.Process().create_time()


def stage_name(argv: list[str] | None = None) -> str:
    """The DVC stage name of this process, e.g. `featurize@sim_kuka-vgg16`, from its script and arguments."""
    argv = sys.argv if argv is None else argv
    name = Path(argv[0]).stem
    args = [a for a in argv[1:] if not a.startswith("-")]
    return f"{name}@{'-'.join(args)}" if args else name


def mark_startup_done() -> None:
    _record["startup_s"] = round(time.time() - process_start(), 3)


def record(**values) -> None:
    """Stage-specific numbers (frames/s, peak memory, ...) for the timing file."""
    _record.update(values)


def write(stage: str | None = None) -> Path:
    from dmlram.core.atomic import write_json
    from dmlram.core.layout import timing_path

    path = timing_path(stage or stage_name())
    total = round(time.time() - process_start(), 3)
    write_json(path, {"stage": stage or stage_name(), **_record, "total_s": total})
    return path
