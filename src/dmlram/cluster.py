"""Ray, the engine that fetch and featurize run on.

By default `connect` starts a local Ray instance sized to this machine (Ray counts its CPUs and
GPUs); with `RAY_ADDRESS` set (e.g. `RAY_ADDRESS=auto` after `ray start --head`, or
`ray://head:10001`) the same stages run on that cluster with no other change. `make repro`
starts one local head for the whole `dvc repro`, so each stage connects in about a second
instead of starting Ray itself (~8 s on 2 cores): `python -m dmlram.cluster dvc repro` does
that for any command. Tasks get absolute paths: a worker's working directory is not the project's.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import socket
import subprocess
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path

from .errors import DmlramError
from .progress import progress

log = logging.getLogger(__name__)


def connect():
    """The `ray` module, initialised once per process (local instance, or RAY_ADDRESS)."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no network calls home
    import ray

    if not ray.is_initialized():
        address = os.environ.get("RAY_ADDRESS") or None
        ray.init(address=address, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING,
                 configure_logging=False)
        log.info("ray: %s, %s", "cluster at " + address if address else "local instance", ray.cluster_resources())
    return ray


def data_context():
    """Ray Data's context, set for stages: the user's own error raised as itself (it names the file
    and the fix), and Ray Data's console output limited to critical lines: its error reports
    repeat that error with a remote traceback, and its full log stays in the Ray session's
    logs/ray-data folder."""
    import ray.data

    connect()
    ctx = ray.data.DataContext.get_current()
    ctx.raise_original_map_exception = True
    ctx.enable_progress_bars = False  # the stage draws its own bar
    ctx.print_on_execution_start = False
    for handler in logging.getLogger("ray.data").handlers:
        if isinstance(handler, logging.StreamHandler) and not isinstance(handler, logging.FileHandler):
            handler.setLevel(logging.CRITICAL)
    return ctx


def node_cpus() -> int:
    """CPUs of the smallest node with any (what one task or actor can count on)."""
    ray = connect()
    cpus = [n["Resources"].get("CPU", 0) for n in ray.nodes() if n.get("Alive") and n["Resources"].get("CPU", 0) > 0]
    return int(min(cpus)) if cpus else 1


def unwrap(exc: BaseException) -> BaseException:
    """The user's error inside a RayTaskError (a ContractError names the file and the fix;
    Ray's wrapper would bury it in a remote traceback)."""
    seen, node = set(), exc
    while node is not None and id(node) not in seen:
        seen.add(id(node))
        cause = getattr(node, "cause", None)  # a RayTaskError: may itself subclass the user's error
        if isinstance(node, DmlramError) and not isinstance(cause, BaseException):
            return node
        node = cause if isinstance(cause, BaseException) else node.__cause__ or node.__context__
    return exc


def gather(refs: Iterable, desc: str, unit: str) -> list:
    """Results of Ray object refs in their order, with progress as they finish; the first error
    raised as the user's error, the remaining tasks cancelled."""
    ray = connect()
    refs = list(refs)
    pending, done = list(refs), 0
    with progress(total=len(refs), desc=desc, unit=unit) as bar:
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            try:
                ray.get(ready)
            except Exception as exc:
                for ref in pending:
                    ray.cancel(ref, force=True)
                raise unwrap(exc) from None
            done += 1
            bar.update(1)
    return ray.get(refs)


@contextlib.contextmanager
def private_head(cpus: int | None = None) -> Iterator[str]:
    """Start a Ray head for this machine alone (a free port, its own temp dir) and yield its
    address (no dashboard, no log monitor: the stages do not forward workers' logs, and its
    polling took ~1.5% of a core for the whole run); on exit stop exactly its processes (`ray
    stop` would stop every Ray here, a user's cluster included). `make repro`, the tests and
    bench/scale.py run the stages against one."""
    import psutil

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    temp_dir = f"/tmp/ray-dmlram-{port}"  # short: Ray's socket paths must fit in 107 bytes
    ray_cli = shutil.which("ray", path=str(Path(sys.executable).parent)) or "ray"
    cmd = [ray_cli, "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port), "--temp-dir", temp_dir,
           "--include-dashboard=false", "--include-log-monitor=false", "--disable-usage-stats",
           *(["--num-cpus", str(cpus)] if cpus else [])]
    proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"})
    if proc.returncode:
        raise RuntimeError(f"`{' '.join(cmd)}` failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    address = f"127.0.0.1:{port}"
    try:
        yield address
    finally:
        mine = head_processes(address)
        for p in mine:
            with contextlib.suppress(psutil.Error):
                p.terminate()
        _, alive = psutil.wait_procs(mine, timeout=10)
        for p in alive:  # gcs_server can outlive its raylet on SIGTERM: it would leak, one per run
            with contextlib.suppress(psutil.Error):
                p.kill()
        psutil.wait_procs(alive, timeout=10)
        shutil.rmtree(temp_dir, ignore_errors=True)


def head_processes(address: str) -> list:
    """The processes of the private head at `address`: those naming its temp dir (GCS, raylet,
    agents) and their descendants (workers and actors, whose command line Ray replaces)."""
    import psutil

    temp_dir = f"/tmp/ray-dmlram-{address.rsplit(':', 1)[-1]}"
    roots = [p for p in psutil.process_iter(["cmdline"]) if any(temp_dir in c for c in p.info["cmdline"] or ())]
    found = {p.pid: p for p in roots}
    for root in roots:
        try:
            found.update((c.pid, c) for c in root.children(recursive=True))
        except psutil.Error:
            continue
    return list(found.values())


def main(argv: list[str] | None = None) -> int:
    """`python -m dmlram.cluster CMD...`: run CMD with RAY_ADDRESS set to a private head, or to
    the cluster already named by RAY_ADDRESS."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        print("usage: python -m dmlram.cluster CMD [ARGS...]  (e.g. dvc repro)", file=sys.stderr)
        return 2
    if os.environ.get("RAY_ADDRESS"):
        return subprocess.call(argv)
    with private_head() as address:
        return subprocess.call(argv, env={**os.environ, "RAY_ADDRESS": address})


if __name__ == "__main__":
    sys.exit(main())
