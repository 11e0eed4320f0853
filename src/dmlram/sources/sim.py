"""The simulated episode source: a sim dataset's meta and its episodes, each recorded from the
PyBullet scene (`dmlram.sources.scene`) driven by its scripted policy, seeded by (seed, index)
alone, so that fetch's parts made by other processes or machines give the same bytes."""

from __future__ import annotations

from collections.abc import Iterator

from dmlram.core.cameras import camera_of
from dmlram.data.contract import Episode
from dmlram.sources.robots import ACTION_NAMES, CONTROL_HZ, KUKA, PANDA, state_names
from dmlram.sources.scene import Scene
from dmlram.sources.tasks import episode_rng, source_id


def sim_meta(name: str, cfg) -> dict:
    robot = KUKA if cfg.scene == "kuka" else PANDA
    return {
        "dataset": name,
        "source": "sim",
        "scene": cfg.scene,
        "camera": camera_of(cfg.scene, cfg.camera),
        "robot": robot.name,
        "state_names": state_names(robot),
        "action_names": ACTION_NAMES,
        "action_units": "m, m, m, rad, rad, rad, gripper command (1 open, 0 closed)",
        "image_shape": [cfg.image_size, cfg.image_size, 3],
        "image_format": "JPEG",
        "control_hz": CONTROL_HZ,
        "seed": cfg.seed,
    }


def iter_sim_episodes(cfg, start: int = 0, stop: int | None = None) -> Iterator[Episode]:
    """Episodes start..stop-1 (default: all) in index order, in this process. Each depends only
    on (seed, index), so fetch's parts made by other processes or machines give the same bytes."""
    scene = Scene.of(cfg)
    try:
        for index in range(start, cfg.episodes if stop is None else stop):
            episode = scene.run_episode(episode_rng(cfg.seed, index))
            episode.source_id = source_id(cfg.scene, cfg.seed, index)
            yield episode
    finally:
        scene.close()
