import copy
import os
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
# the real Bridge slice, in the repository (tests/data/README.md: provenance, licence, sha256)
BRIDGE_SLICE = ROOT / "tests" / "data" / "bridge_debug" / "bridge_dataset" / "1.0.0"

os.environ.setdefault("DVC_NO_ANALYTICS", "1")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
# Two xdist workers run torch at once (in-process tests, stages), each with a thread per core:
# libgomp's idle threads spin by default and take the cores from the other worker's work.
# Passive waiting changes no result (the same threads do the same sums), only who gets the CPU:
# measured, two ResNet-50 loops side by side took 10.5 s each spinning and 3.3 s passive (one
# alone: 2.2 s and 2.4 s). Set before anything imports torch (libgomp reads it when it loads);
# the stages the tests start inherit it.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


# the default holds out a third of its 60 episodes; the tests' few episodes keep a fifth out, as
# their sizes were chosen for (tiny: 2 test episodes of 8; the real slice: 5 of 25)
TEST_FRACTION = 0.2


def base_params() -> dict:
    """The project's params.yaml, with the tests' held-out fraction."""
    p = yaml.safe_load((ROOT / "params.yaml").read_text())
    p["window"]["test_fraction"] = TEST_FRACTION
    return p


def section(key: str, **changes):
    """A validated section of the project's params.yaml (e.g. "image.head"), with some fields changed."""
    from dmlram.core.params import validate_params

    node = validate_params(base_params())
    for part in key.split("."):
        node = getattr(node, part)
    return node.model_copy(update=changes)


def train_briefly(net, inputs, target, text=None, *, steps: int, lr: float) -> float:
    """Full-batch Adam on net(inputs, zero state, text) against `target` (numpy arrays): the last loss."""
    import torch

    opt = torch.optim.Adam(net.parameters(), lr=lr)
    x, s, y = torch.from_numpy(inputs), torch.zeros(len(inputs), 2), torch.from_numpy(target)
    t = torch.from_numpy(text) if text is not None else None
    for _ in range(steps):
        opt.zero_grad()
        loss = torch.nn.functional.mse_loss(net(x, s, t), y)
        loss.backward()
        opt.step()
    return loss.item()


def tiny_params(**overrides) -> dict:
    """The project's params.yaml shrunk to seconds: one tiny sim dataset, small images, random weights."""
    p = base_params()
    p["datasets"] = ["tiny"]
    p["data"] = {
        "on_bad_episode": "drop",
        "tiny": {"source": "sim", "scene": "bridge", "episodes": 8, "max_steps": 12, "image_size": 32,
                 "action_noise": 0.1, "seed": 0, "camera": "moving"},
    }
    p["window"]["folds"] = 3
    p["image"].update({"compare": ["resnet"], "backbone": "resnet", "weights": "random", "input_size": 32,
                       "batch_size": 16, "precision": "fp32", "device": "cpu"})
    p["image"]["head"].update({"hidden": 16, "epochs": 5, "patience": 2})
    p["state"].update({"compare": ["rf"], "regressor": "rf"})
    p["state"]["rf"]["n_estimators"] = 5
    p["fusion"].update({"channels": 4, "epochs": 5, "patience": 2})
    p["spatial"].update({"backbone": "resnet", "keypoints": 4, "hidden": 8, "epochs": 3, "patience": 2})
    p["seeds"] = 2  # two replicates: every replicate path runs, at twice one's training time
    p["evaluate"]["bootstrap"] = 50
    p["rollout"]["fresh_conditions"] = 2
    # two: the expert's round, then a mixed one; the spatial variant's rounds too
    p["dagger"].update({"rounds": 2, "conditions": 2, "spatial": True})
    p["perception"].update({"layouts": 6, "keypoints": 4, "width": 4, "epochs": 2, "patience": 2})
    p["privileged"]["mlp"].update({"hidden": [16], "max_iter": 20})  # the tiny scene is bridge's: its head is the MLP
    for key, value in overrides.items():
        target = p
        *path, last = key.split(".")
        for part in path:
            target = target[part]
        target[last] = value
    return p


@pytest.fixture
def params():
    return copy.deepcopy(tiny_params())


@pytest.fixture(scope="session")
def tiny_in_parts(tmp_path_factory):
    """The tiny dataset in parts of 2 episodes (4 parts) and its windows (one part per raw part):
    (raw folder, windows folder), shared by the tests of the part-by-part readers."""
    from dmlram.core.params import validate_params
    from dmlram.data.windows import window_dataset
    from dmlram.sources.source import open_source

    from memory import write_episodes

    root = tmp_path_factory.mktemp("parted")
    source = open_source("tiny", validate_params(tiny_params()).dataset("tiny"))
    write_episodes(root / "raw", source.meta, source.episodes(), episodes_per_part=2)
    window_dataset(root / "raw", root / "windows", section("window", folds=3), seed=0)
    return root / "raw", root / "windows"


@pytest.fixture(scope="session")
def tiny_steps(tmp_path_factory):
    """A tiny simulated dataset written through the contract, shared by the tests that read one."""
    from dmlram.core.params import validate_params
    from dmlram.sources.source import open_source

    from memory import write_episodes

    cfg = validate_params(tiny_params()).dataset("tiny")
    out = tmp_path_factory.mktemp("raw") / "tiny"
    source = open_source("tiny", cfg)
    meta = write_episodes(out, source.meta, source.episodes())
    return out, meta


@pytest.fixture(scope="session")
def ray_head():
    """One private Ray head (with its own token) for the tests that use Ray, started by the first
    of them and stopped at the end of the session; None when RAY_ADDRESS names the user's cluster.
    The other tests never start Ray: with no RAY_ADDRESS the stages run in-process."""
    if os.environ.get("RAY_ADDRESS"):
        yield None
        return
    from dmlram.core.cluster import private_head

    with private_head(cpus=os.cpu_count() or 1) as head:
        try:
            yield head
        finally:
            import ray

            ray.shutdown()  # this process's own connection first, so the head stops quietly


@pytest.fixture
def on_ray(ray_head, monkeypatch):
    """This test's fetch and featurize (in this process and in the stages it starts) run on Ray:
    the session's private head, or the user's RAY_ADDRESS cluster."""
    if ray_head is not None:
        point_ray_at(monkeypatch, ray_head.env)
    monkeypatch.setenv("DMLRAM_ENGINE", "ray")
    return ray_head


def point_ray_at(monkeypatch, env: dict) -> None:
    """This test's Ray clients (this process and the stages it starts) pointed at a cluster on
    loopback that has a token of its own: `env` (Ray's variables, `dmlram.core.cluster.LOOPBACK_ENV`
    among them) set, a RAY_AUTH_TOKEN of the user's removed (Ray would prefer it)."""
    monkeypatch.delenv("RAY_AUTH_TOKEN", raising=False)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    from ray._private import ray_constants

    # Ray reads the loopback switch once, when first imported: where this process imported it
    # before, it would look for the nodes at the machine's external address and hang
    monkeypatch.setattr(ray_constants, "ENABLE_RAY_CLUSTER", False)


# Under pytest-xdist (`-n 2 --dist loadgroup`, as `make test` runs), the tests that share one
# expensive fixture run in one worker, so it is built once; the rest go to whichever worker is free.
SHARED_BY_GROUP = {"ray": {"ray_head", "two_nodes"}, "pipeline": {"project", "shared"}}


def pytest_collection_modifyitems(items):
    for item in items:
        names = set(item.fixturenames)
        if getattr(getattr(item, "callspec", None), "params", {}).get("engine") == "ray":
            names.add("ray_head")  # asks for `on_ray` inside the test
        for group, fixtures in SHARED_BY_GROUP.items():
            if names & fixtures:
                item.add_marker(pytest.mark.xdist_group(group))
                break

