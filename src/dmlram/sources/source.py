"""Opening an episode source. Each gives the dataset's meta (names, shapes, rate), its plan of parts and
the episodes of each part.

`open_source` checks what it can (paths, layouts, cameras) before any episode is produced. A
part is a JSON-able dict (`index` plus whatever the source needs to find its episodes: a block
of sim episodes, one TFDS shard) so that a fetch task anywhere in a Ray cluster can re-open the
source and read just that part.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from dmlram.data.contract import Episode

SIM_EPISODES_PER_PART = 8  # a sim part: 8 episodes, a few MB at 128 px; enough parts to keep 2+ cores busy


@dataclass
class Source:
    meta: dict
    total: int  # episodes it will try to produce (for progress bars)
    parts: list[dict]  # the plan: one dict per part, in episode-id order
    part_episodes: Callable[[dict], Iterator[tuple[int, Episode]]]  # (episode id, episode) of one part

    def episodes(self) -> Iterator[Episode]:
        """Every episode, in id order, in this process."""
        for part in self.parts:
            for _, ep in self.part_episodes(part):
                yield ep


def open_source(name: str, cfg) -> Source:
    if cfg.source == "sim":
        from dmlram.sources.sim import iter_sim_episodes, sim_meta

        parts = [{"index": i, "episodes": [start, min(start + SIM_EPISODES_PER_PART, cfg.episodes)]}
                 for i, start in enumerate(range(0, cfg.episodes, SIM_EPISODES_PER_PART))]

        def part_episodes(part: dict) -> Iterator[tuple[int, Episode]]:
            start, stop = part["episodes"]
            return zip(range(start, stop), iter_sim_episodes(cfg, start=start, stop=stop))

        return Source(sim_meta(name, cfg), cfg.episodes, parts, part_episodes)
    from dmlram.sources.rlds import open_rlds

    return open_rlds(name, cfg)


# What a resumed fetch must also agree with: the code that makes and writes parts. It is not in
# the parts (their bytes stay those of the episodes, so a comment-only edit re-makes them
# byte-identical and DVC stops there); it lives in the run marker of an interrupted fetch
# (dmlram.sources.fetch), so a resume after a code change re-makes every part.
PART_CODE = ("sources", "data")  # the packages of src/dmlram whose code decides what a part holds


def fingerprint(cfg, on_bad: str) -> str:
    """What a resumed fetch must agree with to keep a finished part: the dataset's params and
    what fetch does with bad episodes (stored in each part). A part written under another
    fingerprint is re-made, so a resumed fetch never mixes parts of other params."""
    payload = {"cfg": cfg.model_dump(mode="json"), "on_bad": on_bad}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def code_hash() -> str:
    """sha256 of every module of PART_CODE, by relative path and bytes (comments included: a
    resume is rare, and re-making its parts costs only time)."""
    root = Path(__file__).resolve().parents[1]
    digest = hashlib.sha256()
    for package in PART_CODE:
        for module in sorted((root / package).rglob("*.py")):
            digest.update(str(module.relative_to(root)).encode() + b"\0" + module.read_bytes() + b"\0")
    return digest.hexdigest()[:16]
