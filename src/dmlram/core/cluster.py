"""Ray, the engine that fetch and featurize run on.

By default `connect` starts a local Ray instance sized to this machine (Ray counts its CPUs and
GPUs); with `RAY_ADDRESS` set (e.g. `RAY_ADDRESS=auto` after `ray start --head`, or
`ray://head:10001`) the same stages run on that cluster with no other change, authenticating
with that cluster's own token as Ray finds it (RAY_AUTH_TOKEN, RAY_AUTH_TOKEN_PATH or
~/.ray/auth_token). Without RAY_ADDRESS the stages do not use Ray at all (`engine_from_env`);
`python -m dmlram.core.cluster dvc repro` runs them on one private local head for the whole command,
so each stage connects in about a second instead of starting Ray itself (~8 s on 2 cores).
Tasks get absolute paths: a worker's working directory is not the project's.

Token authentication (Ray's default since 2.59 for local clusters, 2.61 for all): a private head
generates a token of its own, keeps it in its temp dir (mode 0600) and hands it to its clients
through Ray's documented variables RAY_AUTH_MODE and RAY_AUTH_TOKEN_PATH (`Head.env`). It never
reads or writes the user's ~/.ray.
"""

from __future__ import annotations

import contextlib
import logging
import os
import secrets
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

from dmlram.core.errors import DmlramError
from dmlram.core.progress import progress

log = logging.getLogger(__name__)

REACH_TIMEOUT_S = 5.0  # how long a cluster's address may take to answer before we say it does not


ENGINE_ENV = "DMLRAM_ENGINE"
ENGINES = ("auto", "local", "ray")


def engine_from_env() -> str:
    """The engine fetch and featurize run on, `local` or `ray`, from DMLRAM_ENGINE (default
    `auto`): with `auto`, Ray when RAY_ADDRESS names a cluster, this machine's processes
    otherwise. On one machine both put one single-threaded worker on each core and embed alike
    (VGG16, sim_kuka, 2-core AMD EPYC: Ray 38-40 frames/s, the old one-process local engine 28:
    bench/results/featurize-engines-vgg16-amd-epyc.json), and starting Ray costs seconds per
    stage. The outputs are the same either way (tests/test_scale.py); the engine used is
    recorded in each stage's metrics/timing/ file, outside the cached data."""
    engine = os.environ.get(ENGINE_ENV, "") or "auto"
    if engine not in ENGINES:
        raise DmlramError(f"{ENGINE_ENV}={engine!r}: expected one of {', '.join(ENGINES)} (unset: auto)")
    if engine == "auto":
        return "ray" if os.environ.get("RAY_ADDRESS") else "local"
    return engine


class ClusterError(DmlramError):
    """The Ray cluster named by RAY_ADDRESS cannot be used (unreachable, or it refused us)."""


def connect():
    """The `ray` module, initialised once per process (local instance, or RAY_ADDRESS)."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no network calls home
    import ray

    if not ray.is_initialized():
        address = os.environ.get("RAY_ADDRESS") or None
        if address:
            check_reachable(address)
        try:
            ray.init(address=address, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING,
                     configure_logging=False)
        except Exception as exc:  # Ray's own message, often many lines: keep its first one
            first = next((line.strip() for line in str(exc).splitlines() if line.strip()), type(exc).__name__)
            first = first.split(". ", 1)[0].rstrip(".")[:300]  # Ray's first sentence says what went wrong
            where = f"the Ray cluster at RAY_ADDRESS={address}" if address else "a local Ray instance"
            raise ClusterError(f"could not connect to {where}: {first}; {_HINT}") from None
        log.info("ray: %s, %s", "cluster at " + address if address else "local instance", ray.cluster_resources())
    return ray


_ALONE = "or unset RAY_ADDRESS to run on this machine alone"
_HINT = ("check that the cluster is running and that this machine has its token (RAY_AUTH_TOKEN, RAY_AUTH_TOKEN_PATH "
         f"or ~/.ray/auth_token), {_ALONE}")


def check_reachable(address: str, timeout: float = REACH_TIMEOUT_S) -> None:
    """Fail fast, in one line, when nothing listens at RAY_ADDRESS's host:port (Ray itself would
    retry for a minute and end in a traceback). `auto` is left to Ray: it names a local head."""
    target = address.removeprefix("ray://")
    if target == "auto" or "://" in target:
        return
    host, _, port = target.rpartition(":")
    if not host or not port.isdigit():
        raise ClusterError(f"RAY_ADDRESS={address!r}: expected host:port, ray://host:port or auto")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except OSError as exc:
        raise ClusterError(f"RAY_ADDRESS={address}: nothing answers at {host}:{port} ({exc.strerror or exc}); "
                           f"start the cluster (`ray start --head`) {_ALONE}") from None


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


STOP_GRACE_S = 5.0
# Ray's switch for "no multi-node cluster": every Ray process of the head then uses (and listens
# on) loopback, not this machine's external address (Ray's default off Windows and macOS).
LOOPBACK_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}


@dataclass(frozen=True)
class Head:
    """A private Ray head: its address, the file holding its token, and the session (process
    group leader) that every process it started belongs to."""

    address: str
    token_path: Path
    session: int

    @property
    def env(self) -> dict[str, str]:
        """What a client process needs to reach this head (and only it)."""
        return {"RAY_ADDRESS": self.address, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(self.token_path),
                **LOOPBACK_ENV}

    def environ(self, base: Mapping[str, str] | None = None) -> dict[str, str]:
        """`base` (default os.environ) pointed at this head; a RAY_AUTH_TOKEN there would take
        precedence over the head's token file in Ray, so it is left out."""
        base = os.environ if base is None else base
        return {**{k: v for k, v in base.items() if k != "RAY_AUTH_TOKEN"}, **self.env}


def hold_head() -> None:
    """The private head's own process (`private_head` starts it in a new session): start Ray
    for this machine, print its GCS address, and keep it up until stdin closes."""
    temp_dir, cpus = sys.argv[1], int(sys.argv[2])
    import ray

    ray.init(_node_ip_address="127.0.0.1", num_cpus=cpus or None, include_dashboard=False, _temp_dir=temp_dir,
             log_to_driver=False, configure_logging=False, logging_level=logging.WARNING)
    print(ray.get_runtime_context().gcs_address, flush=True)
    sys.stdin.read()
    ray.shutdown()


@contextlib.contextmanager
def private_head(cpus: int | None = None) -> Iterator[Head]:
    """Start a Ray head for this machine alone and yield it: a process of its own in a new
    session, which starts Ray with its own temp dir and token, listening on loopback only, with
    no dashboard and no Ray Client server (`ray start --head` would start one on port 10001 of
    every interface, and leave it running after `ray stop`). On exit the head shuts Ray down, and
    whatever of its session is still alive gets SIGTERM then SIGKILL: no process it started
    remains (`ray stop` would stop every Ray here, a user's cluster included).
    `python -m dmlram.core.cluster`, the tests that use Ray and `bench/scale.py --engine ray` run
    the stages against one."""
    import tempfile

    # short: Ray's socket paths must fit in 107 bytes
    temp_dir = Path(tempfile.mkdtemp(prefix="ray-dmlram-", dir="/tmp" if os.path.isdir("/tmp") else None))
    token_path = temp_dir / "auth_token"
    token_path.touch(mode=0o600)
    token_path.write_text(secrets.token_hex(32))  # the head's own: never the user's ~/.ray/auth_token
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "RAY_AUTH_TOKEN")}
    env.update({"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(token_path), "RAY_USAGE_STATS_ENABLED": "0",
                **LOOPBACK_ENV})
    cmd = [sys.executable, "-c", "from dmlram.core.cluster import hold_head; hold_head()", str(temp_dir), str(cpus or 0)]
    log_path = temp_dir / "head.log"  # a file, not a pipe: nobody reads the head's stderr while it runs
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True,
                                env=env, start_new_session=True)
    head = Head("", token_path, proc.pid)
    try:  # from here on, whatever happens (a head that hangs, Ctrl-C while it starts), the cleanup runs
        address = _read_line(proc, HEAD_START_TIMEOUT_S)
        if proc.poll() is not None or not address:
            raise RuntimeError(f"the private Ray head did not start within {HEAD_START_TIMEOUT_S:.0f} s:\n"
                               f"{log_path.read_text()[-2000:]}")
        head = Head(address, token_path, proc.pid)
        yield head
    finally:
        with contextlib.suppress(OSError):
            proc.stdin.close()  # the head shuts Ray down and exits
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
        # a worker the raylet was starting as it stopped can appear after one sweep: sweep until none is left
        deadline = time.monotonic() + 20
        while (left := head_processes(head)) and time.monotonic() < deadline:
            _stop(left)
        proc.wait()
        shutil.rmtree(temp_dir, ignore_errors=True)


HEAD_START_TIMEOUT_S = 120.0  # Ray's start on a loaded 2-core machine: ~8 s; a head silent for this long is stuck


def _read_line(proc: subprocess.Popen, timeout: float) -> str:
    """The head's first line of output (its address), or "" if it gives none within `timeout`."""
    import selectors

    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        if not sel.select(timeout):
            return ""
    return proc.stdout.readline().strip()


def _stop(procs: list) -> None:
    import psutil

    for p in procs:
        with contextlib.suppress(psutil.Error):
            p.terminate()
    # gcs_server (and Ray's monitor) may outlive SIGTERM (measured: > 12 s): SIGKILL after a grace
    _, alive = psutil.wait_procs(procs, timeout=STOP_GRACE_S)
    for p in alive:
        with contextlib.suppress(psutil.Error):
            p.kill()
    psutil.wait_procs(alive, timeout=10)


def head_processes(head: Head) -> list:
    """The live processes of the private head: those of its session (Ray's own processes, its
    workers and actors) and any that names its temp dir and left the session."""
    import psutil

    temp_dir = str(head.token_path.parent)
    found = []
    for p in psutil.process_iter(["cmdline", "status"]):
        with contextlib.suppress(psutil.Error, OSError):
            if p.info["status"] == psutil.STATUS_ZOMBIE:
                continue
            if os.getsid(p.pid) == head.session or any(temp_dir in c for c in p.info["cmdline"] or ()):
                found.append(p)
    return found


def _interrupt(_signum, _frame):
    raise KeyboardInterrupt


CHILD_GRACE_S = 60.0  # after a forwarded signal, how long CMD (dvc and its stage) may take to clean up
POLL_S = 0.5  # how often the wrapper looks whether CMD is done


def run_forwarding_signals(argv: list[str], env: Mapping[str, str] | None = None) -> int:
    """Run CMD in a process group of its own and wait for it; a SIGINT or SIGTERM this process
    gets goes to that whole group (dvc and the stage it runs, as Ctrl-C in a terminal reaches
    them), once, and CMD is given CHILD_GRACE_S to clean up before SIGKILL. Returns CMD's exit
    status (128 + the signal's number if a signal ended it, as a shell says).

    The handlers are set before CMD starts: a child inherits an ignored signal across exec, and a
    process started in the background of a script (or by a CI runner) ignores SIGINT, so dvc and
    its stage would ignore the forwarded Ctrl-C and be killed only when the grace ran out.
    A handled signal is reset to its default in the child."""
    import signal

    got: list[int] = []  # the first signal, once it came
    sent: list[bool] = []
    child: subprocess.Popen | None = None

    def send() -> None:
        if got and child is not None and not sent:
            sent.append(True)
            with contextlib.suppress(ProcessLookupError):
                os.killpg(child.pid, got[0])

    def forward(signum, _frame):
        if not got:
            got.append(signum)
            send()

    previous = {sig: signal.signal(sig, forward) for sig in (signal.SIGINT, signal.SIGTERM)}
    deadline = None
    try:
        child = subprocess.Popen(argv, env=None if env is None else dict(env), process_group=0)
        send()  # a signal that came while CMD was starting
        # short waits, not one blocking one: a wait started before the signal would go on with no
        # timeout after the handler ran, and a CMD that ignores the signal would keep the wrapper
        # (and the head) forever
        while (code := child.poll()) is None:
            if got and deadline is None:
                deadline = time.monotonic() + CHILD_GRACE_S
            if deadline is not None and time.monotonic() > deadline:  # signalled, and still not done: no more grace
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(child.pid, signal.SIGKILL)
                code = child.wait()
                break
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.wait(timeout=POLL_S)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 128 - code if code < 0 else code


def main(argv: list[str] | None = None) -> int:
    """`python -m dmlram.core.cluster CMD...`: run CMD with RAY_ADDRESS set to a private head, or to
    the cluster already named by RAY_ADDRESS. SIGINT/SIGTERM reach CMD, the wrapper waits for it,
    then stops the head (run_forwarding_signals, private_head)."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        print("usage: python -m dmlram.core.cluster CMD [ARGS...]  (e.g. dvc repro)", file=sys.stderr)
        return 2
    if os.environ.get("RAY_ADDRESS"):
        return run_forwarding_signals(argv)
    import signal

    signal.signal(signal.SIGTERM, _interrupt)  # while the head starts, SIGTERM too unwinds through its cleanup
    try:
        with private_head() as head:
            return run_forwarding_signals(argv, head.environ())
    except KeyboardInterrupt:  # Ctrl-C while the head was starting: it is stopped, CMD never ran
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
