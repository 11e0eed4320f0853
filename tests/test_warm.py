"""The warm server (dmlram.core.warm): a stage forked from it behaves as the same script in a
process of its own, and a killed client takes its stage with it."""

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from dmlram.core import warm

from conftest import ROOT

SCRIPT = r'''
import json, os, sys
data = {"argv": sys.argv, "cwd": os.getcwd(), "path0": sys.path[0], "umask": os.umask(0o022),
        "colour": os.environ.get("COLOUR"), "stdin": sys.stdin.read(),
        "own_modules": sorted(m for m in sys.modules if m == "dmlram" or m.startswith("dmlram.")),
        "started_env": "DMLRAM_STAGE_STARTED" in os.environ, "pid": os.getpid()}
print(json.dumps(data))
print("to stderr", file=sys.stderr)
sys.exit(int(sys.argv[1]))
'''


def private_env():
    """The environment of a run whose servers are its own: a short private TMPDIR (a socket's
    path must fit in 108 bytes), its servers stopped at the end."""
    tmp = tempfile.mkdtemp(prefix="w", dir="/tmp")
    e = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "COLOUR": "green", "TMPDIR": tmp}
    e.pop(warm.ENABLE_ENV, None)
    yield e
    launch(["--stop"], e, tmp)
    shutil.rmtree(tmp, ignore_errors=True)


@pytest.fixture(scope="module")
def env():
    """One private server for the tests that leave it running."""
    yield from private_env()


@pytest.fixture
def own_env():
    yield from private_env()


def launch(args, env, cwd, stdin="", **kwargs):
    return subprocess.run([sys.executable, "-m", "dmlram.core.warm", *args], cwd=cwd, env=env, input=stdin,
                          capture_output=True, text=True, timeout=120, **kwargs)


def wait_for_server(env, cwd, script) -> None:
    """Run once (this starts the server), then until a run is forked by it."""
    deadline = time.time() + 90
    while time.time() < deadline:
        proc = subprocess.Popen([sys.executable, "-m", "dmlram.core.warm", str(script), "0"], cwd=cwd, env=env,
                                stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, text=True)
        out, _ = proc.communicate(timeout=60)
        if json.loads(out)["pid"] != proc.pid:  # forked by the server, not run in the launcher
            return
        time.sleep(0.5)
    raise AssertionError("no warm server came up")


def test_a_script_forked_by_the_server_runs_as_in_its_own_process(env, tmp_path):
    script = tmp_path / "stage.py"
    script.write_text(SCRIPT)
    work = tmp_path / "work"
    work.mkdir()
    cold = launch([str(script), "3", "more"], {**env, warm.ENABLE_ENV: "0"}, work, stdin="input text")
    wait_for_server(env, work, script)
    warm_run = launch([str(script), "3", "more"], env, work, stdin="input text")
    for run in (cold, warm_run):
        assert run.returncode == 3 and run.stderr == "to stderr\n", run.stderr
    a, b = json.loads(cold.stdout), json.loads(warm_run.stdout)
    assert b["own_modules"] == []  # the stage imports this project's code afresh, from disk
    assert a["started_env"] and b["started_env"]  # timing's startup_s counts from the launcher's start
    for key in ("argv", "cwd", "path0", "umask", "colour", "stdin"):
        assert a[key] == b[key], key
    assert a["argv"] == [str(script), "3", "more"] and a["path0"] == str(tmp_path) and a["stdin"] == "input text"
    # another environment is another server: this one's imports never serve it
    assert warm.fingerprint({**env, "COLOUR": "red"}) != warm.fingerprint(env)
    assert warm.fingerprint({**env, "DVC_STAGE": "x", "PWD": "/", "DMLRAM_DEBUG": "1"}) == warm.fingerprint(env)


def test_signals_and_failures_end_the_launcher_as_they_end_the_stage(env, tmp_path):
    script = tmp_path / "stage.py"
    script.write_text(SCRIPT)
    wait_for_server(env, tmp_path, script)
    failing = tmp_path / "failing.py"
    failing.write_text("raise RuntimeError('broken stage')\n")
    run = launch([str(failing)], env, tmp_path)
    assert run.returncode == 1 and "RuntimeError: broken stage" in run.stderr
    killed = tmp_path / "killed.py"
    killed.write_text("import os, signal\nos.kill(os.getpid(), signal.SIGTERM)\n")
    assert launch([str(killed)], env, tmp_path).returncode == -signal.SIGTERM
    # Ctrl-C reaches the launcher; it forwards it to the stage, which ends as Python ends on it
    sleeper = tmp_path / "sleeper.py"
    sleeper.write_text("import sys, time\nprint('ready', flush=True)\ntime.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-m", "dmlram.core.warm", str(sleeper)], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline() == "ready\n"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGINT and "KeyboardInterrupt" in err


def test_a_killed_launcher_takes_its_stage_and_the_stages_children_with_it(env, tmp_path):
    script = tmp_path / "stage.py"
    script.write_text(SCRIPT)
    wait_for_server(env, tmp_path, script)
    pids = tmp_path / "pids"
    forker = tmp_path / "forker.py"
    forker.write_text(f"import os, time\nchild = os.fork()\nif child == 0:\n    time.sleep(120)\n    os._exit(0)\n"
                      f"open({str(pids)!r}, 'w').write(f'{{os.getpid()}} {{child}}')\ntime.sleep(120)\n")
    proc = subprocess.Popen([sys.executable, "-m", "dmlram.core.warm", str(forker)], cwd=tmp_path, env=env)
    deadline = time.time() + 60
    while not (pids.is_file() and pids.read_text()) and time.time() < deadline:
        time.sleep(0.05)
    stage, child = (int(p) for p in pids.read_text().split())
    assert stage != proc.pid
    proc.kill()
    proc.wait()
    deadline = time.time() + 10
    while any(alive(p) for p in (stage, child)) and time.time() < deadline:
        time.sleep(0.05)
    assert not any(alive(p) for p in (stage, child))


def alive(pid: int) -> bool:
    """Running (a zombie waiting for its parent to reap it is not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_stopping_leaves_no_server_and_the_next_run_still_works(own_env, tmp_path):
    env = own_env
    script = tmp_path / "stage.py"
    script.write_text(SCRIPT)
    wait_for_server(env, tmp_path, script)
    assert launch(["--stop"], env, tmp_path).stdout == "stopped 1 warm server(s)\n"
    folder = Path(env["TMPDIR"]) / f"dmlram-{os.getuid()}"
    deadline = time.time() + 10
    while list(folder.glob("warm-*")) and time.time() < deadline:
        time.sleep(0.05)
    assert list(folder.glob("warm-*")) == []  # a clean exit leaves no socket, lock or log
    assert launch(["--stop"], env, tmp_path).stdout == "stopped 0 warm server(s)\n"
    run = launch([str(script), "0"], env, tmp_path)  # no server: runs in its own process (and starts one)
    assert run.returncode == 0 and json.loads(run.stdout)["argv"] == [str(script), "0"]
