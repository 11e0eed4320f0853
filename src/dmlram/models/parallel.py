"""Independent small fits of one stage (and rollout chunks) on every core of this machine.

The training stages fit many small models (a head per backbone, a fusion per pair), each on one
thread: one thread is as fast for models this size and bitwise reproducible, but it leaves the
other cores idle. `fork_map` runs the fits in forked worker processes instead, one thread each.
A forked worker starts in milliseconds with everything the stage imported (a fresh Python
process importing torch costs seconds here, a Ray worker more), and each fit is exactly what it
is alone (its own seed, one thread), so the outputs are the same bytes whatever the number of
workers. Work that outgrows one machine goes to Ray (`dmlram.core.cluster`) instead; closed-loop rollouts
use it too, one chunk of episodes per worker.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence

_job: Callable | None = None
_items: Sequence = ()


def available_cpus() -> int:
    return len(os.sched_getaffinity(0))


def _run(i: int):
    import torch

    torch.set_num_threads(1)
    return _job(_items[i])


def fork_map(fn: Callable, items: Sequence, workers: int | None = None) -> list:
    """[fn(item) for item in items], in up to `workers` (default: this machine's CPUs) forked
    processes, results in the order of `items`. With one worker or one item, in this process.
    `fn` may be a closure: the workers inherit it by fork, only the results are pickled. An
    exception in a worker is raised here. Call it before this process runs any backward pass:
    torch refuses autograd in a child forked after that (the stages fork before their first fit)."""
    global _job, _items
    workers = min(len(items), workers or available_cpus())
    if workers <= 1:
        return [fn(item) for item in items]
    _job, _items = fn, items
    try:
        # fork: the workers start with this process's modules and data; the pool is torn down
        # before the stage goes on, so no thread of this process races a fork
        with multiprocessing.get_context("fork").Pool(workers) as pool:
            return pool.map(_run, range(len(items)), chunksize=1)
    finally:
        _job, _items = None, ()
