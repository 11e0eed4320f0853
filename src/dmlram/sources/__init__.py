"""Episode sources. Each gives the dataset's meta (names, shapes, rate) and an episode iterator.

`open_source` checks what it can (paths, layouts, cameras) before any episode is produced.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

from ..contract import Episode


@dataclass
class Source:
    meta: dict
    total: int  # episodes it will try to produce (for progress bars)
    episodes: Callable[[], Iterator[Episode]]


def open_source(name: str, cfg, workers: int = 1) -> Source:
    if cfg.source == "sim":
        from .sim import iter_sim_episodes, sim_meta

        return Source(sim_meta(name, cfg), cfg.episodes, lambda: iter_sim_episodes(cfg, workers))
    from .rlds import open_rlds

    return open_rlds(name, cfg)
