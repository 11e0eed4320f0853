"""fetch: one Ray task per part of a dataset (a block of sim episodes, a TFDS shard), each
writing its part atomically; parts that already validate under this fingerprint are skipped,
so a killed fetch resumes where it stopped (the stage's output is `persist: true` in dvc.yaml,
so DVC leaves the finished parts in place for the re-run)."""

from __future__ import annotations

import logging
from pathlib import Path

from .contract import finish_parts, finished_part, write_part
from .sources import fingerprint, open_source

log = logging.getLogger(__name__)


def fetch_part(name: str, cfg, part: dict, out_dir: str, meta: dict, on_bad: str, stamp: str) -> dict:
    """Write one part (runs in a Ray worker: re-opens the source there)."""
    source = open_source(name, cfg)
    return write_part(out_dir, part["index"], meta, source.part_episodes(part), on_bad=on_bad, fingerprint=stamp)


def fetch_dataset(name: str, cfg, out_dir: str | Path, on_bad: str) -> dict:
    """Fetch dataset `name` into out_dir through Ray; returns its meta (see dmlram.contract)."""
    from .cluster import connect, gather

    out_dir = Path(out_dir).resolve()
    source = open_source(name, cfg)  # checks paths, layout, camera before any work
    stamp = fingerprint(cfg, on_bad)
    summaries, todo = {}, []
    for part in source.parts:
        done = finished_part(out_dir, part["index"], stamp)
        if done is not None:
            summaries[part["index"]] = done
        else:
            todo.append(part)
    log.info("%s: %s source, %d episodes in %d part(s); %d already written, %d to fetch -> %s", name, cfg.source,
             source.total, len(source.parts), len(summaries), len(todo), out_dir)
    if todo:
        ray = connect()
        task = ray.remote(num_cpus=1)(fetch_part)
        refs = [task.remote(name, cfg, part, str(out_dir), source.meta, on_bad, stamp) for part in todo]
        for summary in gather(refs, desc=f"fetch {name}", unit="part"):
            summaries[summary["part"]] = summary
    return finish_parts(out_dir, source.meta, list(summaries.values()))
