"""Multi-node, tested on one machine: fetch and featurize on a two-node Ray cluster
(`ray.cluster_utils.Cluster`, each node a raylet of its own) give the same bytes as the local
engine, and a node killed mid-fetch is retried. In a process of its own: a process connects to
one Ray cluster at a time, and the session's private head may be up."""

import subprocess
import sys

import numpy as np
import pytest

from dmlram.data.contract import COLUMNS, read_steps
from dmlram.data.features import read_features
from dmlram.features.featurize import EmbedJob, featurize
from dmlram.sources.fetch import fetch_dataset

from conftest import ROOT, tiny_params

pytestmark = pytest.mark.slow

TWO_NODES = r"""
import os, secrets, sys, threading, time
from pathlib import Path

out = Path(sys.argv[1])
token = out / "token"
token.write_text(secrets.token_hex(32))
os.environ.update(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN_PATH=str(token), RAY_USAGE_STATS_ENABLED="0")
from ray.cluster_utils import Cluster

cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False,
                                                          "node_ip_address": "127.0.0.1"})
doomed = cluster.add_node(num_cpus=1, node_ip_address="127.0.0.1")
cluster.add_node(num_cpus=1, node_ip_address="127.0.0.1")
cluster.wait_for_nodes()
os.environ["RAY_ADDRESS"] = cluster.address
import ray

from dmlram.core.params import validate_params
from dmlram.features.featurize import EmbedJob, featurize
from dmlram.sources.fetch import fetch_dataset

sys.path.insert(0, str(Path(sys.argv[2]) / "tests"))
from conftest import tiny_params

cfg = validate_params(tiny_params(**{"data.tiny.episodes": 40})).dataset("tiny")
raw = out / "raw"


def kill_a_node_once_a_part_is_done():
    while not list(raw.glob("part-*.parquet")):
        time.sleep(0.02)
    cluster.remove_node(doomed, allow_graceful=False)  # SIGKILL: its running tasks die with it
    print("killed a node", flush=True)


killer = threading.Thread(target=kill_a_node_once_a_part_is_done, daemon=True)
killer.start()
fetch_dataset("tiny", cfg, raw, "drop", engine="ray")
killer.join(timeout=60)
print("nodes alive:", sum(n["Alive"] for n in ray.nodes()), flush=True)
featurize(raw, out / "features", EmbedJob("resnet", "random", 32, "fp32", "cpu", 0, batch_size=16), engine="ray")
ray.shutdown()
cluster.shutdown()
print("done", flush=True)
"""


def test_a_two_node_cluster_gives_the_local_bytes_and_survives_a_killed_node(tmp_path):
    run = subprocess.run([sys.executable, "-c", TWO_NODES, str(tmp_path), str(ROOT)], capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    assert "killed a node" in run.stdout and "nodes alive: 2" in run.stdout and "done" in run.stdout
    from dmlram.core.params import validate_params

    cfg = validate_params(tiny_params(**{"data.tiny.episodes": 40})).dataset("tiny")
    fetch_dataset("tiny", cfg, tmp_path / "local-raw", "drop", engine="local")
    for part in sorted((tmp_path / "local-raw").glob("part-*.parquet")):
        assert (tmp_path / "raw" / part.name).read_bytes() == part.read_bytes(), part.name
    assert read_steps(tmp_path / "raw", columns=list(COLUMNS))[0].equals(read_steps(tmp_path / "local-raw", columns=list(COLUMNS))[0])
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)  # each cluster node has one CPU: its actor embeds on one thread
    try:
        featurize(tmp_path / "local-raw", tmp_path / "local-features", EmbedJob("resnet", "random", 32, "fp32", "cpu", 0,
                                                                                 batch_size=16), engine="local")
    finally:
        torch.set_num_threads(before)
    a, _, keys_a = read_features(tmp_path / "features")
    b, _, keys_b = read_features(tmp_path / "local-features")
    assert np.array_equal(a, b) and np.array_equal(keys_a, keys_b)
