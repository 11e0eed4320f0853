"""Scale-out: datasets as Parquet parts written by local processes or Ray tasks, featurize
through Ray Data, the private Ray head, and the faults a long run meets (a killed fetch, a
killed actor, a corrupt shard, an unreachable cluster)."""

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml

from dmlram.core.params import RldsData, validate_params
from dmlram.data.contract import COLUMNS, read_steps
from dmlram.data.features import read_features
from dmlram.features.featurize import EmbedJob, featurize
from dmlram.sources.fetch import fetch_dataset
from dmlram.sources.source import open_source

import rlds_fixtures as fx
from conftest import ROOT, point_ray_at, tiny_params
from memory import write_episodes


def sim_cfg(episodes: int):
    return validate_params(tiny_params(**{"data.tiny.episodes": episodes})).dataset("tiny")


def all_columns(raw_dir) -> pa.Table:
    return read_steps(raw_dir, columns=list(COLUMNS))[0]


@pytest.mark.parametrize("engine", ["local", "ray"])
def test_multi_shard_rlds_is_fetched_one_part_per_shard(engine, tmp_path, request):
    """A TFDS dataset of 2 shards per split becomes one part per shard it needs, read as
    split[{k}shard] by worker processes or Ray tasks; the rows equal those of the same data in one shard."""
    if engine == "ray":
        request.getfixturevalue("on_ray")
    sharded = fx.build(fx.OxeBridge, tmp_path / "sharded", shards=2)
    single = fx.build(fx.OxeBridge, tmp_path / "single", shards=1)
    keys = {"layout": "auto", "splits": ["train", "test"], "max_episodes": 5, "camera": None, "image_size": 32, "resize": "pad"}
    source = open_source("d", RldsData(source="rlds", path=sharded, **keys))
    plan = [(p["split"], p["shard"], p["take"], p["first_id"]) for p in source.parts]
    assert plan == [("train", 0, 3, 0), ("train", 1, 2, 3), ("test", 0, 1, 5), ("test", 1, 1, 6)]
    meta = fetch_dataset("d", RldsData(source="rlds", path=sharded, **keys), tmp_path / "raw", "drop", engine=engine)
    assert len(meta["parts"]) == 4 and meta["episodes"] == 7  # 5 of train, both of test
    one = open_source("d", RldsData(source="rlds", path=single, **keys))
    write_episodes(tmp_path / "ref", one.meta, one.episodes())
    assert all_columns(tmp_path / "raw").equals(all_columns(tmp_path / "ref"))
    assert [e["source_id"] for e in meta["episode_info"]] == [f"train/{i}" for i in range(5)] + ["test/0", "test/1"]


@pytest.mark.parametrize("engine", ["local", "ray"])
def test_sim_parts_from_workers_equal_one_process(engine, tmp_path, request):
    if engine == "ray":
        request.getfixturevalue("on_ray")
    meta = fetch_dataset("tiny", sim_cfg(10), tmp_path / "raw", "drop", engine=engine)
    assert [p["rows"] for p in meta["parts"]] == [8 * 12, 2 * 12]
    source = open_source("tiny", sim_cfg(10))
    write_episodes(tmp_path / "ref", source.meta, source.episodes())
    assert all_columns(tmp_path / "raw").equals(all_columns(tmp_path / "ref"))


def test_a_killed_fetch_resumes_and_skips_the_finished_parts(tmp_path):
    """SIGKILL the fetch stage once its first part is on disk; the re-run keeps that part (same
    file, untouched), fetches only the rest, and the dataset equals an uninterrupted fetch."""
    params = tiny_params(**{"data.tiny.episodes": 40})
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    raw = tmp_path / "data" / "raw" / "tiny"
    cmd = [sys.executable, str(ROOT / "stages" / "fetch.py"), "tiny"]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 300
    while not list(raw.glob("part-*.parquet")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    finished = {p.name: p.stat().st_mtime_ns for p in raw.glob("part-*.parquet")}
    assert finished and not (raw / "meta.json").exists(), "the kill came after the fetch had finished"
    rerun = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert f"{len(finished)} kept from an interrupted run, {5 - len(finished)} to fetch" in rerun.stderr
    assert {n: (raw / n).stat().st_mtime_ns for n in finished} == finished  # skipped, not rewritten
    assert not [p for p in raw.iterdir() if ".tmp-" in p.name]  # the killed tasks' temporaries are gone
    source = open_source("tiny", sim_cfg(40))
    write_episodes(tmp_path / "ref", source.meta, source.episodes())
    assert all_columns(raw).equals(all_columns(tmp_path / "ref"))


def test_a_finished_fetch_run_again_remakes_every_part_byte_identical(tmp_path):
    """Only an interrupted run resumes: once meta.json is written, the next run (DVC re-runs fetch
    when its code changes) re-makes every part; the same code gives the same bytes."""
    fetch_dataset("tiny", sim_cfg(10), tmp_path, "drop")
    before = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in tmp_path.glob("part-*.parquet")}
    assert len(before) == 2 and not (tmp_path / ".fetch-run.json").exists()
    time.sleep(0.01)
    fetch_dataset("tiny", sim_cfg(10), tmp_path, "drop")
    after = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in tmp_path.glob("part-*.parquet")}
    assert after.keys() == before.keys()
    assert all(after[n][0] != before[n][0] for n in before)  # rewritten...
    assert all(after[n][1] == before[n][1] for n in before)  # ...to the same bytes


def test_an_interrupted_run_is_not_resumed_under_other_code(tmp_path, monkeypatch):
    """The run marker of a killed fetch holds the hash of the code that writes parts: after an
    edit to that code, its finished parts are re-made, not kept."""
    import dmlram.sources.fetch as fetch

    fetch_dataset("tiny", sim_cfg(10), tmp_path, "drop")
    kept = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("part-*.parquet")}
    (tmp_path / "meta.json").unlink()  # as a run killed before its end leaves it
    marker = {"fingerprint": fetch.fingerprint(sim_cfg(10), "drop"), "code": fetch.code_hash()}
    (tmp_path / fetch.RUN_MARKER).write_text(json.dumps(marker))
    monkeypatch.setattr(fetch, "code_hash", lambda: "edited-code")
    fetch_dataset("tiny", sim_cfg(10), tmp_path, "drop")
    assert all((tmp_path / n).stat().st_mtime_ns != t for n, t in kept.items())
    # the same marker under the same code resumes: nothing re-made
    kept = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("part-*.parquet")}
    (tmp_path / "meta.json").unlink()
    (tmp_path / fetch.RUN_MARKER).write_text(json.dumps({**marker, "code": "edited-code"}))
    fetch_dataset("tiny", sim_cfg(10), tmp_path, "drop")
    assert {n: (tmp_path / n).stat().st_mtime_ns for n in kept} == kept


def test_the_part_code_hash_covers_the_scene_and_the_contract():
    from dmlram.sources.source import PART_CODE

    root = ROOT / "src" / "dmlram"
    covered = {m for package in PART_CODE for m in (root / package).rglob("*.py")}
    assert root / "sources" / "scene.py" in covered and root / "data" / "contract.py" in covered


def test_parts_of_other_params_are_refetched(tmp_path):
    """A part only counts as finished under the fingerprint of the params that made it."""
    fetch_dataset("tiny", sim_cfg(10), tmp_path, "drop")
    other = validate_params(tiny_params(**{"data.tiny.episodes": 10, "data.tiny.seed": 3})).dataset("tiny")
    meta = fetch_dataset("tiny", other, tmp_path, "drop")
    source = open_source("tiny", other)
    write_episodes(tmp_path / "ref", source.meta, source.episodes())
    assert all_columns(tmp_path).equals(all_columns(tmp_path / "ref")) and meta["episodes"] == 10


@pytest.fixture(scope="module")
def raw_two_parts(tmp_path_factory):
    out = tmp_path_factory.mktemp("raw2")
    source = open_source("tiny", sim_cfg(12))
    write_episodes(out, source.meta, source.episodes())
    return out


JOB = EmbedJob("resnet", "random", 32, "fp32", "cpu", 0, batch_size=16)


def featurize_local_as_an_actor(raw, out, job):  # needs on_ray: it asks Ray for the actors' cores
    """The local engine at the torch thread count of the Ray actors (bit for bit holds at the same
    thread count; a reduction split over threads may differ in the last bits on some CPUs)."""
    import torch

    from dmlram.core.cluster import node_cpus
    from dmlram.features.featurize import MAX_CPU_ACTORS_PER_NODE

    cpus = node_cpus()
    before = torch.get_num_threads()
    torch.set_num_threads(cpus // min(cpus, MAX_CPU_ACTORS_PER_NODE))
    try:
        return featurize(raw, out, job, engine="local")
    finally:
        torch.set_num_threads(before)


def test_ray_and_local_featurize_agree_bit_for_bit_and_float16_halves_the_files(raw_two_parts, tmp_path, on_ray):
    ray_info = featurize(raw_two_parts, tmp_path / "ray", JOB, engine="ray")
    featurize_local_as_an_actor(raw_two_parts, tmp_path / "local", JOB)
    a, info_a, keys_a = read_features(tmp_path / "ray")
    b, info_b, keys_b = read_features(tmp_path / "local")
    assert np.array_equal(a, b) and np.array_equal(keys_a, keys_b) and info_a == info_b
    assert sorted(p.name for p in (tmp_path / "ray").glob("part-*.parquet")) == ["part-00000.parquet", "part-00001.parquet"]
    assert ray_info["engine"] == "ray" and len(a) == 12 * 12
    from dataclasses import replace

    # float16 is applied by the one writer both engines feed (features.featurize.FeaturesWriter,
    # in this process), so the local engine shows it without a third Ray run
    featurize_local_as_an_actor(raw_two_parts, tmp_path / "half", replace(JOB, feature_dtype="float16"))
    h, info_h, _ = read_features(tmp_path / "half")
    assert h.dtype == np.float32 and info_h["feature_dtype"] == "float16"
    assert np.allclose(h, a, rtol=2e-3, atol=1e-3)
    field = pq.read_schema(tmp_path / "half" / "part-00000.parquet").field("embedding")
    assert field.type.value_type == pa.float16()


def test_an_actor_killed_mid_featurize_is_retried_and_the_output_is_identical(raw_two_parts, tmp_path, monkeypatch, on_ray):
    import dmlram.features.featurize

    featurize_local_as_an_actor(raw_two_parts, tmp_path / "clean", JOB)
    marker = tmp_path / "died"

    class DiesOnce(dmlram.features.featurize.EmbedActor):
        """The production actor, except that the first one to get a batch exits at once (a
        local class: Ray pickles it by value, so its workers need not import this module)."""

        def __call__(self, parts):
            if not marker.exists():
                marker.write_text(str(os.getpid()))
                os._exit(1)
            return super().__call__(parts)

    monkeypatch.setattr(dmlram.features.featurize, "EmbedActor", DiesOnce)
    featurize(raw_two_parts, tmp_path / "faulty", JOB, engine="ray")
    assert marker.exists()  # it did die
    a, _, keys_a = read_features(tmp_path / "faulty")
    b, _, keys_b = read_features(tmp_path / "clean")
    assert np.array_equal(a, b) and np.array_equal(keys_a, keys_b)


@pytest.fixture
def two_nodes(monkeypatch):
    """A Ray cluster of two nodes on this machine (`ray.cluster_utils.Cluster`: a head that runs
    nothing and two worker nodes of one CPU each, all on loopback, with a token of their own; a
    node is declared dead after ~2 s of missed health checks instead of Ray's ~15 s), and this
    test's fetch and featurize pointed at it by RAY_ADDRESS, as a user points the stages at theirs.
    Yields (the cluster, its two worker nodes)."""
    import secrets
    import shutil
    import tempfile

    from dmlram.core.cluster import LOOPBACK_ENV

    temp = Path(tempfile.mkdtemp(prefix="ray2n-"))  # short: Ray's sockets live under it
    token = temp / "token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    # RAY_TMPDIR: the cluster's address file goes under `temp` too, not into /tmp/ray (which
    # Cluster does not create: on a machine that never ran Ray the head failed to start)
    point_ray_at(monkeypatch, {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(token), "RAY_USAGE_STATS_ENABLED": "0",
                               "RAY_TMPDIR": str(temp), **LOOPBACK_ENV})
    import ray
    from ray.cluster_utils import Cluster

    ray.shutdown()  # this process's connection to the session's private head, if it has one
    health = {"health_check_period_ms": 500, "health_check_failure_threshold": 4, "health_check_initial_delay_ms": 0}
    cluster = None
    try:  # the temp dir goes even when the head fails to start
        cluster = Cluster(initialize_head=True, head_node_args={
            "num_cpus": 0, "node_ip_address": "127.0.0.1", "include_dashboard": False, "temp_dir": str(temp / "ray"),
            "_system_config": health})
        nodes = [cluster.add_node(num_cpus=1, node_ip_address="127.0.0.1") for _ in range(2)]
        monkeypatch.setenv("RAY_ADDRESS", cluster.address)
        monkeypatch.setenv("DMLRAM_ENGINE", "ray")
        yield cluster, nodes
    finally:
        ray.shutdown()
        if cluster is not None:
            cluster.shutdown()
        shutil.rmtree(temp, ignore_errors=True)


def test_fetch_and_featurize_on_two_nodes_give_the_local_engine_s_bytes(two_nodes, raw_two_parts, tmp_path):
    import ray

    from dmlram.core.cluster import connect

    connect()
    assert sum(1 for n in ray.nodes() if n["Alive"] and n["Resources"].get("CPU", 0) > 0) == 2
    meta = fetch_dataset("tiny", sim_cfg(10), tmp_path / "raw", "drop", engine="ray")
    source = open_source("tiny", sim_cfg(10))
    write_episodes(tmp_path / "ref", source.meta, source.episodes())
    assert len(meta["parts"]) == 2 and all_columns(tmp_path / "raw").equals(all_columns(tmp_path / "ref"))
    assert featurize(raw_two_parts, tmp_path / "ray", JOB, engine="ray")["engine"] == "ray"
    featurize_local_as_an_actor(raw_two_parts, tmp_path / "local", JOB)
    a, info_a, keys_a = read_features(tmp_path / "ray")
    b, info_b, keys_b = read_features(tmp_path / "local")
    assert np.array_equal(a, b) and np.array_equal(keys_a, keys_b) and info_a == info_b


def test_a_node_killed_mid_featurize_is_retried_on_the_other_and_the_output_is_identical(two_nodes, raw_two_parts, tmp_path,
                                                                                          monkeypatch):
    """The first actor to get a part stalls; its whole node (raylet, workers) is then killed. Ray
    Data restarts the actor and retries the part on the node that is left: the same bytes."""
    import threading

    import ray

    import dmlram.features.featurize

    cluster, nodes = two_nodes
    marker = tmp_path / "stalled-on"

    class StallsOnce(dmlram.features.featurize.EmbedActor):
        def __call__(self, parts):
            if not marker.exists():
                marker.write_text(ray.get_runtime_context().get_node_id())
                time.sleep(60)  # killed with its node long before
            return super().__call__(parts)

    killed = []

    def kill_the_stalled_node():
        deadline = time.time() + 120
        while not marker.exists() and time.time() < deadline:
            time.sleep(0.05)
        time.sleep(0.2)  # the node id written whole
        node = next((n for n in nodes if marker.exists() and n.node_id == marker.read_text()), None)
        if node is not None:
            cluster.remove_node(node, allow_graceful=False)
            killed.append(node.node_id)

    featurize_local_as_an_actor(raw_two_parts, tmp_path / "clean", JOB)
    monkeypatch.setattr(dmlram.features.featurize, "EmbedActor", StallsOnce)
    killer = threading.Thread(target=kill_the_stalled_node, daemon=True)
    killer.start()
    featurize(raw_two_parts, tmp_path / "faulty", JOB, engine="ray")
    killer.join()
    assert killed, "no actor stalled on a worker node"
    alive = {n["NodeID"] for n in ray.nodes() if n["Alive"]}
    assert killed[0] not in alive and len(alive) == 2  # the head and the node that finished the job
    a, _, keys_a = read_features(tmp_path / "faulty")
    b, _, keys_b = read_features(tmp_path / "clean")
    assert np.array_equal(a, b) and np.array_equal(keys_a, keys_b)


def test_a_private_head_stops_all_of_its_processes_and_nothing_else(ray_head):
    """While up: its processes (found by its session), every one listening on loopback only, no
    Ray Client server. After exit: none of them is left, by pid or by session, and the session's
    other head is untouched."""
    if ray_head is None:
        pytest.skip("RAY_ADDRESS names the user's cluster: no session head to compare with")
    import ipaddress

    import psutil

    from dmlram.core.cluster import head_processes, private_head

    with private_head(cpus=1) as head:
        mine = head_processes(head)
        pids = {p.pid for p in mine}
        assert len(mine) >= 3 and head.address != ray_head.address  # the head, its GCS and raylet at least
        assert head.token_path.read_text() != ray_head.token_path.read_text()  # a token of its own
        assert not any("ray.util.client.server" in " ".join(p.cmdline()) for p in mine)
        listening = [c.laddr for c in psutil.net_connections(kind="inet") if c.status == psutil.CONN_LISTEN and c.pid in pids]
        assert listening and all(ipaddress.ip_address(a.ip.removeprefix("::ffff:")).is_loopback for a in listening), listening
    left = []
    for pid in pids:
        with contextlib.suppress(psutil.Error):
            if psutil.Process(pid).status() != psutil.STATUS_ZOMBIE:
                left.append(pid)
    assert left == [] and head_processes(head) == [] and not head.token_path.exists()
    assert head_processes(ray_head)  # the session's head is untouched


RAY_TASK = """
import os
from dmlram.core.cluster import connect
ray = connect()
print("answer", ray.get(ray.remote(lambda: 6 * 7).remote()))
print("head session", ray.get(ray.remote(lambda: os.getsid(0)).remote()))
"""


def fresh_env(home, **extra) -> dict:
    """This environment as a new machine's: an empty HOME, no Ray variables of any cluster."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_") and k != "DMLRAM_ENGINE"}
    return {**env, "HOME": str(home), "XDG_CACHE_HOME": str(home / ".cache"), **extra}


def test_a_private_head_runs_a_task_on_a_machine_that_never_ran_ray(tmp_path):
    """Ray >= 2.61 enforces token authentication and `ray start` makes no token: the private head
    brings its own, without reading or writing the user's ~/.ray."""
    home = tmp_path / "home"
    home.mkdir()
    cmd = [sys.executable, "-m", "dmlram.core.cluster", sys.executable, "-c", RAY_TASK]
    run = subprocess.run(cmd, cwd=tmp_path, env=fresh_env(home), capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "answer 42" in run.stdout
    assert not (home / ".ray").exists()  # no token written for the user
    session = int(re.search(r"head session (\d+)", run.stdout).group(1))
    assert session != os.getsid(0)  # the head ran in a session of its own ...
    import psutil

    left = []
    for p in psutil.process_iter(["status"]):
        with contextlib.suppress(OSError, psutil.Error):  # a zombie waits for its reaping, it no longer runs
            if os.getsid(p.pid) == session and p.info["status"] != psutil.STATUS_ZOMBIE:
                left.append((p.pid, p.name()))
    assert left == []  # ... and no process of it outlived the command


@pytest.mark.parametrize("address", ["127.0.0.1:9", "ray://127.0.0.1:9"])
def test_an_unreachable_cluster_is_one_line_naming_it_within_seconds(tmp_path, address):
    start = time.monotonic()
    cmd = [sys.executable, str(ROOT / "stages" / "fetch.py"), "tiny"]
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(tiny_params()))
    run = subprocess.run(cmd, cwd=tmp_path, env=fresh_env(tmp_path, RAY_ADDRESS=address), capture_output=True, text=True,
                         timeout=120)
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 2, run.stderr[-3000:]
    assert lines[-1].startswith("error: RAY_ADDRESS=") and address in lines[-1] and "unset RAY_ADDRESS" in lines[-1]
    assert "Traceback" not in run.stderr
    assert time.monotonic() - start < 60  # not Ray's minute of retries (the stage itself starts in a few seconds)
    assert not (tmp_path / "data" / "raw" / "tiny").exists()  # nothing half-written


def test_a_cluster_that_refuses_the_token_is_one_line(ray_head, tmp_path):
    """The session's head, asked with a wrong token: the stage stops with one line naming the address."""
    if ray_head is None:
        pytest.skip("RAY_ADDRESS names the user's cluster")
    cmd = [sys.executable, str(ROOT / "stages" / "fetch.py"), "tiny"]
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(tiny_params()))
    env = fresh_env(tmp_path, **{**ray_head.env, "RAY_AUTH_TOKEN": "0" * 64})
    run = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 2, run.stderr[-3000:]
    last = run.stderr.strip().splitlines()[-1]
    assert last.startswith("error: could not connect to the Ray cluster at RAY_ADDRESS=" + ray_head.address), last
    assert not (tmp_path / "data" / "raw" / "tiny").exists()


SLOW_STAGE = """stages:
  slow:
    cmd: python -c "import time, pathlib; pathlib.Path('started').touch(); time.sleep(120)"
    outs:
      - never.txt
"""


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_a_signal_to_the_wrapper_reaches_dvc_and_stops_the_whole_head(tmp_path, signame):
    """`python -m dmlram.core.cluster dvc repro`, signalled while the stage runs: the signal goes
    to dvc and its stage, the wrapper waits for them, then the private head goes with every
    process and its temp dir. The wrapper is started as a script's background job starts it, with
    SIGINT ignored (what a child inherits across exec): dvc and the stage must still get it, and
    end on it, not on the SIGKILL after the grace."""
    import psutil

    home = tmp_path / "home"
    home.mkdir()
    repo = tmp_path / "repo"
    repo.mkdir()
    env = fresh_env(home, DVC_NO_ANALYTICS="1", PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")
    subprocess.run("git init -q && dvc init -q", shell=True, cwd=repo, env=env, check=True)
    (repo / "dvc.yaml").write_text(SLOW_STAGE)
    # `trap "" INT` and exec: the wrapper starts with SIGINT ignored, as a background job does
    wrapper = subprocess.Popen(["sh", "-c", 'trap "" INT; exec "$@"', "sh", sys.executable, "-m", "dmlram.core.cluster",
                                "dvc", "repro"], cwd=repo, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                               text=True)
    deadline = time.time() + 240
    while not (repo / "started").exists() and time.time() < deadline and wrapper.poll() is None:
        time.sleep(0.1)
    assert (repo / "started").exists(), wrapper.stderr.read()[-2000:] if wrapper.poll() is not None else "stage never started"
    family = psutil.Process(wrapper.pid).children(recursive=True)
    holder = [p for p in family if "hold_head" in " ".join(p.cmdline())]
    assert len(holder) == 1
    head_dir = holder[0].cmdline()[-2]  # hold_head's arguments: its temp dir, its CPUs
    assert head_dir.startswith("/tmp/ray-dmlram-") and os.path.isdir(head_dir)
    assert any("dvc" in " ".join(p.cmdline()) for p in family)
    wrapper.send_signal(getattr(signal, signame))
    code = wrapper.wait(timeout=120)
    assert code not in (0, 128 + signal.SIGKILL), code  # stopped by the signal, not killed when the grace ran out
    alive = []
    for p in family:
        with contextlib.suppress(psutil.Error):
            if p.status() != psutil.STATUS_ZOMBIE:
                alive.append(" ".join(p.cmdline())[:80])
    assert alive == []  # dvc and the stage went with the wrapper
    named = []
    for p in psutil.process_iter(["cmdline", "status"]):
        with contextlib.suppress(psutil.Error):
            if p.info["status"] != psutil.STATUS_ZOMBIE and any(head_dir in c for c in p.info["cmdline"] or ()):
                named.append(p.pid)
    assert named == [] and not os.path.exists(head_dir)  # no process of the head, no temp dir


def test_a_command_that_ignores_the_forwarded_signal_is_killed_after_the_grace(tmp_path):
    """run_forwarding_signals, signalled while it waits: CMD gets the signal; one that ignores it
    is SIGKILLed once CHILD_GRACE_S is up (here 2 s), and the wrapper returns."""
    ignoring = "import pathlib, signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); pathlib.Path('ready').touch(); time.sleep(300)"
    wrapper_code = ("import sys; import dmlram.core.cluster as c; c.CHILD_GRACE_S = 2.0; "
                    f"sys.exit(c.run_forwarding_signals([sys.executable, '-c', {ignoring!r}]))")
    wrapper = subprocess.Popen([sys.executable, "-c", wrapper_code], cwd=tmp_path)
    deadline = time.time() + 60
    while not (tmp_path / "ready").exists() and time.time() < deadline:
        time.sleep(0.1)
    assert (tmp_path / "ready").exists()
    time.sleep(0.5)  # the wrapper is inside its wait when the signal comes
    wrapper.send_signal(signal.SIGINT)
    assert wrapper.wait(timeout=60) == 128 + signal.SIGKILL  # killed after the grace, not waited on forever
