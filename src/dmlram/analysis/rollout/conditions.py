"""Which initial conditions a rollout starts from: the held-out test episodes (mapped through
fetch's meta.json to the sim episode index that seeded them), and fresh conditions that no
episode of any split used (sim episode indices from FRESH_OFFSET on: fetch draws indices below
`episodes`), the same for every policy."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from dmlram.core import layout
from dmlram.core.errors import ContractError

# the first sim episode index of the fresh conditions: far above any dataset's `episodes`, so that
# they stay the same conditions when a dataset grows
FRESH_OFFSET = 1_000_000
# conditions to choose on (a head, a number of rounds: bench/), never the fresh ones that report the
# choice: above the fresh conditions' (rollout.fresh_conditions <= 10,000), below the layouts'
VALIDATION_OFFSET = 1_500_000


@dataclass(frozen=True)
class InitialCondition:
    episode: int | None  # a test episode's id in the raw and window parts; None: a fresh condition
    source_id: str  # f"{scene}-{seed}-{index}"
    index: int  # the sim episode index: what seeds its initial conditions (object, target, camera, factors)
    seed: int
    recorded_success: bool | None  # what fetch recorded for a test episode; None: a fresh condition
    swap: bool = False  # the same world with the other object named (the bridge scene's instruction swap)


def fresh_conditions(cfg, n: int, first: int = FRESH_OFFSET) -> list[InitialCondition]:
    """`n` initial conditions of `cfg`'s scene and seed that no fetched episode used, from sim
    index `first` (VALIDATION_OFFSET: the ones to choose on)."""
    from dmlram.sources.tasks import source_id

    if cfg.episodes > FRESH_OFFSET:
        raise ContractError(f"{cfg.episodes} episodes reach the fresh rollout conditions' indices ({FRESH_OFFSET}...); "
                            f"use fewer episodes or raise FRESH_OFFSET in dmlram.analysis.rollout.conditions")
    return [InitialCondition(None, source_id(cfg.scene, cfg.seed, first + k), first + k, cfg.seed, None) for k in range(n)]


def held_out_episodes(raw_dir, windows_dir, cfg) -> list[InitialCondition]:
    """The held-out test episodes of the windows in `windows_dir`, mapped through `raw_dir`'s
    meta.json `source_id` to the sim episode index that seeded them; checks that the data were
    fetched with `cfg`'s scene, seed, frame size and camera."""
    from dmlram.core.cameras import camera_of
    from dmlram.data.windows import read_window_columns
    from dmlram.sources.tasks import parse_source_id

    meta_path = Path(raw_dir) / layout.INDEX_FILE
    if not meta_path.is_file():
        raise ContractError(f"{meta_path}: not found; run `dvc repro` (the fetch stage writes it)")
    table = read_window_columns(windows_dir, ["episode", "split"])
    episode, split = table["episode"].to_numpy(), table["split"].to_numpy(zero_copy_only=False)
    test = sorted({int(e) for e in episode[split == "test"]})
    meta = json.loads(meta_path.read_text())
    if meta.get("source") != "sim":
        raise ContractError(f"{meta_path}: not a sim dataset")
    if list(meta.get("image_shape", []))[:1] != [cfg.image_size]:
        raise ContractError(f"{meta_path}: images are {meta.get('image_shape')}, params say {cfg.image_size} px; "
                            "run `dvc repro`")
    camera = camera_of(cfg.scene, cfg.camera)
    if meta.get("camera") != camera:  # the closed loop would see the scene from another camera than the models
        raise ContractError(f"{meta_path}: frames from camera {meta.get('camera')!r}, params say {camera!r}; "
                            "run `dvc repro`")
    info = {int(e["episode"]): e for e in meta["episode_info"]}
    out = []
    for e in test:
        if e not in info:
            raise ContractError(f"{meta_path}: no episode_info for test episode {e}; run `dvc repro`")
        scene, seed, index = parse_source_id(info[e]["source_id"])
        if (scene, seed) != (cfg.scene, cfg.seed):
            raise ContractError(f"{meta_path}: episode {e} is {info[e]['source_id']}, but params say scene "
                                f"{cfg.scene!r} and seed {cfg.seed}; run `dvc repro`")
        out.append(InitialCondition(e, info[e]["source_id"], index, seed, bool(info[e]["success"])))
    if not out:
        raise ContractError(f"{windows_dir}: no test episodes")
    return out
