"""A warm interpreter for the stages: `python -m dmlram.core.warm stages/<stage>.py ARGS...` (every
dvc.yaml command) runs the stage script as `python stages/<stage>.py ARGS...` would, but in a fork
of a background process that has already imported torch, scikit-learn, pandas and the other
heavy libraries, so that a stage's fixed cost is its own imports and params, not ~2-3 s of
library imports (torch alone takes ~1.7 s to import on a 2-core AMD EPYC).

It is the idea of multiprocessing's forkserver across processes. The first stage of a run finds
no server: it runs in its own process as before and starts one in the background, which the
next stages use. The server:

- holds only third-party modules (never this project's code: a stage always runs the source on
  disk) and is named by a fingerprint of what those imports saw: the interpreter, its module
  search path, the environment (but for variables no preloaded library reads, `VOLATILE`), the
  installed packages (their folders' mtimes) and this file. A client whose fingerprint differs
  uses (or starts) another server, so a stage never runs on imports made under other settings;
- serves only its user (a socket in a folder of the user's own, mode 0700, and the peer's uid
  checked), each stage in a fork of its own that takes the client's arguments, working
  directory, umask, environment and standard streams; the client forwards signals to the
  stage's process group and exits with its status (a stage killed by a signal: the same signal);
  a client that dies (e.g. SIGKILL) takes its stage with it;
- exits after `DMLRAM_WARM_IDLE_S` seconds (default 120) without a stage, or when asked
  (`python -m dmlram.core.warm --stop`, which lets running stages finish).

DMLRAM_WARM=0 runs every stage in its own process, without a server (bench/scale.py does, as it
measures each stage's process tree). `metrics/timing`'s `startup_s` counts from the client's
start (`STARTED_ENV`), so it is the stage's whole fixed cost either way.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import hashlib
import json
import os
import runpy
import selectors
import signal
import socket
import subprocess
import sys
import time

from dmlram.core.userdir import user_folder

ENABLE_ENV = "DMLRAM_WARM"  # "0": no server
IDLE_ENV = "DMLRAM_WARM_IDLE_S"
STARTED_ENV = "DMLRAM_STAGE_STARTED"  # the client's process start (epoch s), for timing.startup_s
IDLE_S = 120.0
# what the stages import that is slow to import (seconds on a 2-core AMD EPYC): torch 1.7,
# scikit-learn 1.6 (scipy), dvclive 0.7, matplotlib's pyplot 0.7 (every stage that draws),
# pandas 0.5, torchvision/timm; not TensorFlow, which starts threads when imported (a fork would
# not have them), nor Ray (only fetch and featurize on a cluster use it)
PRELOAD = ("numpy", "pyarrow.parquet", "pandas", "yaml", "pydantic", "psutil", "PIL.Image", "tqdm", "torch", "torch.nn",
           "torchvision", "timm", "sklearn.ensemble", "sklearn.linear_model", "sklearn.multioutput", "sklearn.pipeline",
           "sklearn.preprocessing", "sklearn.model_selection", "sklearn.inspection", "matplotlib.pyplot", "dvclive",
           "pybullet", "pybullet_data")
# environment variables no preloaded library reads: those that differ between the stages of one
# run, and this project's own (only its code reads them, and the server never imports it)
VOLATILE = ("PWD", "OLDPWD", "SHLVL", "_", "PYTEST_CURRENT_TEST")
VOLATILE_PREFIXES = ("DVC_", "DMLRAM_")
MAX_REQUEST = 1 << 20


def fingerprint(env=None) -> str:
    """What a server's imports depend on, hashed: the interpreter, its module search path (but
    the script's folder), the environment (`VOLATILE` aside), the installed packages' folders
    and this file."""
    env = os.environ if env is None else env
    kept = sorted((k, v) for k, v in env.items() if k not in VOLATILE and not k.startswith(VOLATILE_PREFIXES))
    installed = []
    for entry in [*sys.path[1:], __file__]:
        with contextlib.suppress(OSError):
            st = os.stat(entry)
            installed.append((entry, st.st_mtime_ns, st.st_size))
    blob = json.dumps([sys.executable, sys.version, kept, installed])
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def socket_path(key: str | None = None) -> str:
    return os.path.join(user_folder(), f"warm-{key or fingerprint()}.sock")


# --- the client: what a dvc.yaml command runs ---------------------------------------------------
def main(argv: list[str]) -> int:
    if argv[:1] == ["--serve"]:
        return serve(argv[1])
    if argv[:1] == ["--stop"]:
        print(f"stopped {stop_servers()} warm server(s)")
        return 0
    if not argv or not argv[0].endswith(".py"):
        print("usage: python -m dmlram.core.warm stages/<stage>.py [ARGS...] | --stop", file=sys.stderr)
        return 2
    if os.environ.get(ENABLE_ENV, "1") != "0":
        status = _delegate(argv)
        if status is not None:
            return _exit_like(status)
    os.environ[STARTED_ENV] = repr(process_start())
    _run_script(argv)  # raises SystemExit as the script does
    return 0


def process_start() -> float:
    """When this process started (epoch s), to the kernel's clock tick (10 ms). Not psutil's
    create_time: it adds the start's age to the boot time rounded to a whole second (/proc/stat's
    btime), which is off by up to 1 s (0.5 s on the machine these notes were written on)."""
    try:
        with open("/proc/self/stat") as f:
            ticks = int(f.read().rsplit(")", 1)[1].split()[19])  # field 22, starttime
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return time.time() - (uptime - ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):  # not Linux
        import psutil

        return psutil.Process().create_time()


def _run_script(argv: list[str]) -> None:
    """The script as `python script args` runs it: its folder first on sys.path, argv, __main__."""
    script = os.path.abspath(argv[0])
    sys.argv = list(argv)
    sys.path[0] = os.path.dirname(script)
    runpy.run_path(script, run_name="__main__")


def _delegate(argv: list[str]) -> int | None:
    """Run the stage in the warm server's fork: its wait status, or None when no server took it
    (then one is started for the next stage, and this one runs here)."""
    key = fingerprint()
    path = socket_path(key)
    conn = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        conn.connect(path)
        request = {"argv": argv, "cwd": os.getcwd(), "env": dict(os.environ), "umask": _umask(),
                   "started": process_start()}
        socket.send_fds(conn, [json.dumps(request).encode()], [0, 1, 2])
        reply = conn.recv(4096)
    except OSError:
        reply = b""
    if not reply:  # no server, a stale socket, or one shutting down: nothing ran
        conn.close()
        _start_server(key)
        return None
    pid = json.loads(reply)["pid"]

    def forward(signum, _frame):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(pid, signum)

    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT):
        signal.signal(signum, forward)
    reply = conn.recv(4096)
    conn.close()
    if not reply:
        print(f"error: the warm server lost stage process {pid} (see {path[:-5]}.log); "
              f"run again, or with {ENABLE_ENV}=0", file=sys.stderr)
        return 1 << 8
    return json.loads(reply)["status"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _exit_like(status: int) -> int:
    """Exit as the stage process did: its code, or the signal that ended it."""
    if os.WIFSIGNALED(status):
        sig = os.WTERMSIG(status)
        signal.signal(sig, signal.SIG_DFL)
        os.kill(os.getpid(), sig)
        return 128 + sig
    return os.waitstatus_to_exitcode(status)


def _start_server(key: str) -> None:
    log = open(os.path.join(user_folder(), f"warm-{key}.log"), "ab")  # noqa: SIM115 - the server's
    with log:
        subprocess.Popen([sys.executable, "-m", "dmlram.core.warm", "--serve", key], stdin=subprocess.DEVNULL,
                         stdout=log, stderr=log, start_new_session=True)


def stop_servers() -> int:
    """Ask every warm server of this user to exit once its running stages end; how many were asked."""
    import glob

    asked = 0
    for path in glob.glob(os.path.join(user_folder(), "warm-*.sock")):
        with contextlib.suppress(OSError), socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET) as conn:
            conn.connect(path)
            conn.send(b'{"stop": true}')
            conn.recv(16)
            asked += 1
    return asked


# --- the server --------------------------------------------------------------------------------
def serve(key: str) -> int:
    """Import PRELOAD, then fork a stage per request until idle or stopped. Returns in a forked
    stage only (see `_become_stage`); the server itself exits here."""
    import fcntl

    if key != fingerprint():
        print(f"warm server {key}: started under another fingerprint ({fingerprint()}); exiting", flush=True)
        return 0
    path = socket_path(key)
    lock = os.open(path + ".lock", os.O_CREAT | os.O_RDWR, 0o600)
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return 0  # another client started it first
    for name in PRELOAD:
        try:
            __import__(name)
        except ImportError:
            pass
    gc.freeze()  # the preloaded objects: a stage's collections never touch (so never copy) their pages
    sys.stdout.flush()
    ctypes.CDLL(None).fflush(None)  # what a C library printed on import (pybullet does) goes to the log, not to a stage
    idle_s = float(os.environ.get(IDLE_ENV, IDLE_S))
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    listener.bind(path)
    os.chmod(path, 0o600)
    listener.listen(16)
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.signal(signal.SIGCHLD, lambda *_: None)
    signal.set_wakeup_fd(wake_w)
    sel = selectors.DefaultSelector()
    sel.register(listener, selectors.EVENT_READ, "accept")
    sel.register(wake_r, selectors.EVENT_READ, "child")
    running: dict[int, socket.socket] = {}
    stopping, last = False, time.monotonic()
    print(f"warm server {key}: pid {os.getpid()}, {len(PRELOAD)} modules preloaded, idle exit after {idle_s:g} s",
          flush=True)
    while running or not (stopping or time.monotonic() - last > idle_s):
        for event, _ in sel.select(timeout=1.0):
            if event.data == "accept":
                conn, _ = listener.accept()
                request = _receive(conn)
                if request is None:
                    conn.close()
                elif request.get("stop"):
                    stopping = True
                    sel.unregister(listener)
                    listener.close()
                    with contextlib.suppress(FileNotFoundError):
                        os.unlink(path)
                    conn.send(b"ok")
                    conn.close()
                else:
                    pid = os.fork()
                    if pid == 0:
                        sel.close()
                        _become_stage(request, conn, [listener, *running.values()], [lock, wake_r, wake_w])
                        return -1
                    for fd in request["fds"]:
                        os.close(fd)
                    conn.send(json.dumps({"pid": pid}).encode())
                    running[pid] = conn
                    sel.register(conn, selectors.EVENT_READ, pid)
            elif event.data == "child":
                with contextlib.suppress(BlockingIOError):
                    os.read(wake_r, 4096)
            else:  # the client of a running stage hung up: it was killed, the stage goes with it
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(event.data, signal.SIGKILL)
                sel.unregister(event.fileobj)
        while running:
            pid, status = os.waitpid(-1, os.WNOHANG)
            if pid == 0:
                break
            conn = running.pop(pid, None)
            if conn is not None:
                with contextlib.suppress(KeyError):
                    sel.unregister(conn)
                with contextlib.suppress(OSError):
                    conn.send(json.dumps({"status": status}).encode())
                conn.close()
            last = time.monotonic()
    print(f"warm server {key}: exiting ({'stopped' if stopping else 'idle'})", flush=True)
    for leftover in ([] if stopping else [path]) + [path + ".lock", path[:-5] + ".log"]:  # a clean exit leaves nothing
        with contextlib.suppress(FileNotFoundError):
            os.unlink(leftover)
    return 0


def _receive(conn: socket.socket) -> dict | None:
    """A request from a process of this user, or None."""
    import struct

    uid = struct.unpack("3i", conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i")))[1]
    fds = []
    try:
        data, fds, _, _ = socket.recv_fds(conn, MAX_REQUEST, 3)
        if uid != os.getuid():
            raise ValueError(f"uid {uid}")
        request = json.loads(data)
        if not request.get("stop") and len(fds) != 3:
            raise ValueError("no standard streams")
    except (OSError, ValueError) as exc:
        print(f"refused a request: {exc}", flush=True)
        for fd in fds:
            os.close(fd)
        return None
    request["fds"] = fds
    return request


_stage_request: dict | None = None


def _become_stage(request: dict, conn, sockets: list, fds: list[int]) -> None:
    """In the fork: drop the server's files and signal handling, take on the client's process
    state, and forget every module of this project so that the stage imports the code on disk."""
    global _stage_request
    signal.set_wakeup_fd(-1)
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
    for s in [conn, *sockets]:
        s.close()
    for fd in fds:
        os.close(fd)
    os.setsid()  # its own process group, which the client's forwarded signals reach
    for target, fd in enumerate(request["fds"]):
        os.dup2(fd, target)
        os.close(fd)
    os.chdir(request["cwd"])
    os.umask(request["umask"])
    os.environ.clear()
    os.environ.update(request["env"])
    os.environ[STARTED_ENV] = repr(request["started"])
    sys.stdout.reconfigure(line_buffering=os.isatty(1))
    if "numpy" in sys.modules:  # its global generator, fresh as in a new process (`random` reseeds itself on fork)
        sys.modules["numpy"].random.seed()
    for name in [m for m in sys.modules if m == "dmlram" or m.startswith("dmlram.")]:
        del sys.modules[name]
    _stage_request = request


def _run_stage(argv: list[str]) -> None:
    """The forked stage: the script, then the end of a Python process (non-daemon threads joined,
    atexit handlers, streams flushed) but for tearing down its modules, which would write to (and
    so copy) every page it shares with the server, ~1.7 s here for nothing."""
    import atexit
    import threading
    import traceback

    try:
        _run_script(argv)
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        if not isinstance(exc.code, int | None):
            print(exc.code, file=sys.stderr)
    except KeyboardInterrupt:
        traceback.print_exc()
        code = -signal.SIGINT  # as Python ends on an uncaught KeyboardInterrupt: by SIGINT
    except BaseException:
        traceback.print_exc()
        code = 1
    for thread in threading.enumerate():
        if thread is not threading.current_thread() and not thread.daemon:
            thread.join()
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    if code < 0:
        signal.signal(-code, signal.SIG_DFL)
        os.kill(os.getpid(), -code)
    os._exit(code & 0xFF)


if __name__ == "__main__":
    code = main(sys.argv[1:])
    if code == -1 and _stage_request is not None:  # a forked stage, not the server
        _run_stage(_stage_request["argv"])
    sys.exit(code)
