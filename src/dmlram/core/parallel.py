"""Independent small fits of one stage (and rollout chunks) on every core of this machine.

The training stages fit many small models (a head per backbone, a fusion per pair), each on one
thread: one thread is as fast for models this size and bitwise reproducible, but it leaves the
other cores idle. `parallel_map` runs the fits in worker processes instead, one thread each, and
each fit is exactly what it is alone (its own seed, one thread), so the outputs are the same
bytes whatever the number of workers or how they start.

How workers start: on Linux by fork, which starts a worker in milliseconds with everything the
stage imported and its data (a fresh interpreter importing torch costs seconds). Elsewhere
(macOS, where fork is unsafe once system frameworks have started threads, and Windows, where it
does not exist) by spawn, through joblib's loky executor, which sends the job by cloudpickle:
slower to start, the same results. Work that outgrows one machine goes to Ray
(`dmlram.core.cluster`) instead.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
from collections.abc import Callable, Iterator, Sequence

_job: Callable | None = None
_items: Sequence = ()


def available_cpus() -> int:
    """The CPUs this process may run on (its affinity where the OS has one, e.g. under `taskset`)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def default_start_method() -> str:
    """fork where it is the safe start method (Linux); spawn elsewhere."""
    return "fork" if sys.platform.startswith("linux") else "spawn"


def _one_thread(fn: Callable, item, torch_threads: bool = True):
    """fn(item) with torch on one thread (where the caller uses torch: importing it costs seconds)."""
    if torch_threads:
        import torch

        torch.set_num_threads(1)
    return fn(item)


def _run(i: int):
    return _one_thread(_job, _items[i], "torch" in sys.modules)


def parallel_map(fn: Callable, items: Sequence, workers: int | None = None, start_method: str | None = None) -> list:
    """[fn(item) for item in items], in up to `workers` (default: this process's CPUs) worker
    processes of one thread each, results in the order of `items`. With one worker or one item,
    in this process. `fn` may be a closure (inherited by fork, or sent by cloudpickle with spawn);
    an exception in a worker is raised here. Call it before this process runs any backward pass:
    torch refuses autograd in a child forked after that (the stages start workers before their
    first fit)."""
    return list(parallel_imap(fn, items, workers, start_method))


def parallel_imap(fn: Callable, items: Sequence, workers: int | None = None, start_method: str | None = None) -> Iterator:
    """`parallel_map`, each result yielded as soon as it and those before it are done (a stage
    can write and count them as they come)."""
    global _job, _items
    workers = min(len(items), workers or available_cpus())
    if workers <= 1:
        yield from (fn(item) for item in items)
        return
    method = start_method or default_start_method()
    if method == "spawn":
        from joblib import Parallel, delayed

        uses_torch = "torch" in sys.modules
        yield from Parallel(n_jobs=workers, backend="loky", return_as="generator")(
            delayed(_one_thread)(fn, item, uses_torch) for item in items)
        return
    _job, _items = fn, items
    try:
        # the pool is torn down before the stage goes on, so no thread of this process races a fork
        with multiprocessing.get_context("fork").Pool(workers) as pool:
            yield from pool.imap(_run, range(len(items)), chunksize=1)
    finally:
        _job, _items = None, ()
