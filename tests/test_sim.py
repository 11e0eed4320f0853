import hashlib
from types import SimpleNamespace

import numpy as np

from dmlram.contract import decode_image
from dmlram.sources.sim import iter_sim_episodes


def cfg(scene, episodes, **kw):
    base = dict(scene=scene, episodes=episodes, max_steps=45, image_size=32, action_noise=0.1, seed=3)
    return SimpleNamespace(**{**base, **kw})


def digest(episodes) -> str:
    h = hashlib.sha256()
    for ep in episodes:
        for img in ep.images:
            h.update(img)
        h.update(ep.state.tobytes())
        h.update(ep.action.tobytes())
    return h.hexdigest()


def test_same_seed_same_bytes_in_one_or_two_processes():
    one = digest(iter_sim_episodes(cfg("bridge", 2, max_steps=8)))
    again = digest(iter_sim_episodes(cfg("bridge", 2, max_steps=8)))
    parallel = digest(iter_sim_episodes(cfg("bridge", 2, max_steps=8), workers=2))
    other_seed = digest(iter_sim_episodes(cfg("bridge", 2, max_steps=8, seed=4)))
    assert one == again == parallel
    assert one != other_seed


def test_episode_shapes_and_action_convention():
    ep = next(iter_sim_episodes(cfg("kuka", 1, max_steps=6)))
    assert len(ep.images) == len(ep.state) == len(ep.action) == 6
    assert ep.state.shape[1] == 28 and ep.action.shape[1] == 7
    assert decode_image(ep.images[0]).shape == (32, 32, 3)
    assert set(np.unique(ep.action[:, 6])) <= {0.0, 1.0}  # gripper command
    assert np.abs(ep.action[:, :3]).max() < 0.1  # small end-effector deltas, metres


def test_scripted_policy_really_grasps_and_lifts():
    # Real friction grasps (no constraint): stated floors, measured 100% (bridge) and 70-90% (kuka)
    # over 40 episodes at seed 0.
    for scene, floor in (("bridge", 0.8), ("kuka", 0.5)):
        eps = list(iter_sim_episodes(cfg(scene, 6), workers=2))
        rate = np.mean([ep.info["success"] for ep in eps])
        assert rate >= floor, f"{scene}: grasp success {rate:.2f} below {floor}"
        lifted = [ep.info["lift_m"] for ep in eps if ep.info["success"]]
        assert min(lifted) > 0.05
