"""Rendered initial layouts of a sim scene, what perception is taught on (perceive@D): each
layout's first frame (the hand at its home pose, encoded and decoded as the recorded and the
closed loop's frames are) with the task features the scene knows then (`Scene.task_features`: the
named object's pose and the place target), on the bridge scene once with each object named
(`swap`), so that which object is named is independent of where it is.

A layout is a sim episode index from LAYOUT_OFFSET on: above every fetched episode, DAgger round
and fresh condition (`dmlram.analysis.rollout.conditions.FRESH_OFFSET`), so that no rollout that
judges a policy starts from a layout its perception was taught on."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

LAYOUT_OFFSET = 2_000_000
PER_WORKER_CALL = 100  # layouts a forked worker renders per call (one PyBullet world each)


def namings(scene: str) -> tuple[bool, ...]:
    """The `swap`s each layout is rendered with: both objects named in turn where there are two."""
    return (False, True) if scene == "bridge" else (False,)


def render_layouts(cfg, n: int, embed: Callable | None = None) -> dict:
    """The first frames of layouts 0..n-1 of sim dataset config `cfg` (its scene, size, seed and
    camera): {"frames": (R, H, W, 3) uint8, "task": (R, 7) float32, "instruction": [R str],
    "layout": (R,) int}, R = n x len(namings), rendered in worker processes of one thread each
    (`parallel_map`). `embed` (e.g. `MapEmbedder.maps`): applied to each worker's frames where they
    were rendered, its result in "frames" instead."""
    from dmlram.core.parallel import parallel_map

    def chunk(start: int) -> tuple:
        from dmlram.data.contract import decode_image
        from dmlram.sources.scene import Scene
        from dmlram.sources.tasks import episode_rng

        scene = Scene.of(cfg)
        rows = []
        try:
            for k in range(start, min(start + PER_WORKER_CALL, n)):
                for swap in namings(cfg.scene):
                    scene.start_episode(episode_rng(cfg.seed, LAYOUT_OFFSET + k), swap=swap)
                    rows.append((decode_image(scene._image()), scene.task_features(), scene.instruction, k))
        finally:
            scene.close()
        frames = np.stack([r[0] for r in rows])
        return (embed(frames) if embed is not None else frames), rows

    parts = parallel_map(chunk, list(range(0, n, PER_WORKER_CALL)))
    rows = [r for _, part in parts for r in part]
    return {"frames": np.concatenate([frames for frames, _ in parts]), "task": np.stack([r[1] for r in rows]).astype(np.float32),
            "instruction": [r[2] for r in rows], "layout": np.array([r[3] for r in rows], np.int64)}
