"""Which initial conditions a rollout starts from: the held-out test episodes, mapped through
fetch's meta.json to the sim episode index that seeded them."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from dmlram.core.errors import ContractError


@dataclass(frozen=True)
class HeldOutEpisode:
    episode: int  # the id in the raw and window parts (renumbered past dropped episodes)
    source_id: str  # f"{scene}-{seed}-{index}"
    index: int  # fetch's episode index: what seeds its initial conditions
    seed: int
    recorded_success: bool


def held_out_episodes(raw_dir, windows_dir, cfg) -> list[HeldOutEpisode]:
    """The held-out test episodes of the windows in `windows_dir`, mapped through `raw_dir`'s
    meta.json `source_id` to the sim episode index that seeded them; checks that the data were
    fetched with `cfg`'s scene and seed."""
    from dmlram.data.windows import read_window_columns
    from dmlram.sources.sim import parse_source_id

    meta_path = Path(raw_dir) / "meta.json"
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
    info = {int(e["episode"]): e for e in meta["episode_info"]}
    out = []
    for e in test:
        if e not in info:
            raise ContractError(f"{meta_path}: no episode_info for test episode {e}; run `dvc repro`")
        scene, seed, index = parse_source_id(info[e]["source_id"])
        if (scene, seed) != (cfg.scene, cfg.seed):
            raise ContractError(f"{meta_path}: episode {e} is {info[e]['source_id']}, but params say scene "
                                f"{cfg.scene!r} and seed {cfg.seed}; run `dvc repro`")
        out.append(HeldOutEpisode(e, info[e]["source_id"], index, seed, bool(info[e]["success"])))
    if not out:
        raise ContractError(f"{windows_dir}: no test episodes")
    return out
