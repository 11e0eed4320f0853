"""Scale-out: datasets as Parquet parts written by Ray tasks, featurize through Ray Data, and the
faults a long run meets (a killed fetch, a killed actor, a corrupt shard)."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml

from dmlram.contract import COLUMNS, read_steps, write_episodes
from dmlram.features import read_features
from dmlram.featurize import EmbedJob, featurize
from dmlram.fetch import fetch_dataset
from dmlram.params import RldsData, validate_params
from dmlram.sources import open_source

import rlds_fixtures as fx
from conftest import ROOT, tiny_params


def sim_cfg(episodes: int):
    return validate_params(tiny_params(**{"data.tiny.episodes": episodes})).dataset("tiny")


def all_columns(raw_dir) -> pa.Table:
    return read_steps(raw_dir, columns=list(COLUMNS))[0]


def test_multi_shard_rlds_is_fetched_one_part_per_shard_through_ray(tmp_path):
    """A TFDS dataset of 2 shards per split becomes one part per shard it needs, read as
    split[{k}shard] by Ray tasks; the rows equal those of the same data in one shard."""
    sharded = fx.build(fx.OxeBridge, tmp_path / "sharded", shards=2)
    single = fx.build(fx.OxeBridge, tmp_path / "single", shards=1)
    keys = {"layout": "auto", "splits": ["train", "test"], "max_episodes": 5, "camera": None, "image_size": 32, "resize": "pad"}
    source = open_source("d", RldsData(source="rlds", path=sharded, **keys))
    plan = [(p["split"], p["shard"], p["take"], p["first_id"]) for p in source.parts]
    assert plan == [("train", 0, 3, 0), ("train", 1, 2, 3), ("test", 0, 1, 5), ("test", 1, 1, 6)]
    meta = fetch_dataset("d", RldsData(source="rlds", path=sharded, **keys), tmp_path / "raw", "drop")
    assert len(meta["parts"]) == 4 and meta["episodes"] == 7  # 5 of train, both of test
    one = open_source("d", RldsData(source="rlds", path=single, **keys))
    write_episodes(tmp_path / "ref", one.meta, one.episodes())
    assert all_columns(tmp_path / "raw").equals(all_columns(tmp_path / "ref"))
    assert [e["source_id"] for e in meta["episode_info"]] == [f"train/{i}" for i in range(5)] + ["test/0", "test/1"]


def test_sim_parts_through_ray_equal_one_process(tmp_path):
    meta = fetch_dataset("tiny", sim_cfg(10), tmp_path / "raw", "drop")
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
    assert f"{len(finished)} already written, {5 - len(finished)} to fetch" in rerun.stderr
    assert {n: (raw / n).stat().st_mtime_ns for n in finished} == finished  # skipped, not rewritten
    assert not [p for p in raw.iterdir() if ".tmp-" in p.name]  # the killed tasks' temporaries are gone
    source = open_source("tiny", sim_cfg(40))
    write_episodes(tmp_path / "ref", source.meta, source.episodes())
    assert all_columns(raw).equals(all_columns(tmp_path / "ref"))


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


def featurize_local_as_an_actor(raw, out, job):
    """The local engine at the torch thread count of the Ray actors (bit for bit holds at the same
    thread count; a reduction split over threads may differ in the last bits on some CPUs)."""
    import torch

    from dmlram.cluster import node_cpus
    from dmlram.featurize import MAX_CPU_ACTORS_PER_NODE

    cpus = node_cpus()
    before = torch.get_num_threads()
    torch.set_num_threads(cpus // min(cpus, MAX_CPU_ACTORS_PER_NODE))
    try:
        return featurize(raw, out, job, engine="local")
    finally:
        torch.set_num_threads(before)


def test_ray_and_local_featurize_agree_bit_for_bit_and_float16_halves_the_files(raw_two_parts, tmp_path):
    ray_info = featurize(raw_two_parts, tmp_path / "ray", JOB, engine="ray")
    featurize_local_as_an_actor(raw_two_parts, tmp_path / "local", JOB)
    a, info_a, keys_a = read_features(tmp_path / "ray")
    b, info_b, keys_b = read_features(tmp_path / "local")
    assert np.array_equal(a, b) and np.array_equal(keys_a, keys_b) and info_a == info_b
    assert sorted(p.name for p in (tmp_path / "ray").glob("part-*.parquet")) == ["part-00000.parquet", "part-00001.parquet"]
    assert ray_info["engine"] == "ray" and len(a) == 12 * 12
    from dataclasses import replace

    featurize(raw_two_parts, tmp_path / "half", replace(JOB, feature_dtype="float16"), engine="ray")
    h, info_h, _ = read_features(tmp_path / "half")
    assert h.dtype == np.float32 and info_h["feature_dtype"] == "float16"
    assert np.allclose(h, a, rtol=2e-3, atol=1e-3)
    field = pq.read_schema(tmp_path / "half" / "part-00000.parquet").field("embedding")
    assert field.type.value_type == pa.float16()


def test_an_actor_killed_mid_featurize_is_retried_and_the_output_is_identical(raw_two_parts, tmp_path, monkeypatch):
    featurize_local_as_an_actor(raw_two_parts, tmp_path / "clean", JOB)
    marker = tmp_path / "died"
    monkeypatch.setenv("DMLRAM_FAULT_ONCE", str(marker))  # the actor exits on its first batch, once
    featurize(raw_two_parts, tmp_path / "faulty", JOB, engine="ray")
    assert marker.exists()  # it did die
    a, _, keys_a = read_features(tmp_path / "faulty")
    b, _, keys_b = read_features(tmp_path / "clean")
    assert np.array_equal(a, b) and np.array_equal(keys_a, keys_b)


def test_a_private_head_stops_all_of_its_processes_and_nothing_else(ray_head):
    from dmlram.cluster import head_processes, private_head

    with private_head(cpus=1) as address:
        assert head_processes(address) and address != ray_head
    assert head_processes(address) == []
    assert head_processes(ray_head)  # the session's head is untouched
