"""fetch: one task per part of a dataset (a block of sim episodes, a TFDS shard), each
writing its part atomically: in a pool of local processes (one per core), or as Ray tasks on a
cluster (`dmlram.core.cluster.engine_from_env`); the parts are the same either way.

A killed fetch resumes where it stopped (the stage's output is `persist: true` in dvc.yaml, so
DVC leaves the finished parts in place for the re-run), and only then: a run leaves a marker
(RUN_MARKER: its params' fingerprint and the hash of the code that writes parts) until its
meta.json is written. The next run keeps the finished parts only if that marker is there and
agrees; any other run (DVC re-runs fetch because its code or params changed) re-makes every
part, so a part is never older than the code that dvc.lock records for it."""

from __future__ import annotations

import json
import logging
import multiprocessing
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from dmlram.core import timing
from dmlram.core.atomic import write_json
from dmlram.core.parallel import available_cpus
from dmlram.data.contract import finish_parts, finished_part, write_part
from dmlram.sources.source import code_hash, fingerprint, open_source

log = logging.getLogger(__name__)


def fetch_part(name: str, cfg, part: dict, out_dir: str, meta: dict, on_bad: str, stamp: str) -> dict:
    """Write one part (runs in a worker process: re-opens the source there)."""
    source = open_source(name, cfg)
    return write_part(out_dir, part["index"], meta, source.part_episodes(part), on_bad=on_bad, fingerprint=stamp)


def fetch_dataset(name: str, cfg, out_dir: str | Path, on_bad: str, engine: str = "local") -> dict:
    """Fetch dataset `name` into out_dir on `engine` (local or ray); returns its meta (see dmlram.data.contract)."""
    out_dir = Path(out_dir).resolve()
    source = open_source(name, cfg)  # checks paths, layout, camera before any work
    if engine == "ray":  # an unreachable cluster is one line before anything is written
        from dmlram.core.cluster import connect

        connect()
    stamp = fingerprint(cfg, on_bad)
    run_marker = {"fingerprint": stamp, "code": code_hash()}
    resuming = _read_marker(out_dir) == run_marker
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / RUN_MARKER, run_marker)
    summaries, todo = {}, []
    for part in source.parts:
        done = finished_part(out_dir, part["index"], stamp) if resuming else None
        if done is not None:
            summaries[part["index"]] = done
        else:
            todo.append(part)
    log.info("%s: %s source, %d episodes in %d part(s); %d kept from an interrupted run, %d to fetch -> %s", name, cfg.source,
             source.total, len(source.parts), len(summaries), len(todo), out_dir)
    timing.record(engine=engine, parts_fetched=len(todo))
    args = [(name, cfg, part, str(out_dir), source.meta, on_bad, stamp) for part in todo]
    run = _fetch_ray if engine == "ray" else _fetch_local
    for summary in run(args, desc=f"fetch {name}") if todo else ():
        summaries[summary["part"]] = summary
    meta = finish_parts(out_dir, source.meta, list(summaries.values()))
    (out_dir / RUN_MARKER).unlink()
    return meta


RUN_MARKER = ".fetch-run.json"  # present only while a run is unfinished: what a resume must agree with


def _read_marker(out_dir: Path) -> dict | None:
    try:
        return json.loads((out_dir / RUN_MARKER).read_text())
    except (OSError, ValueError):
        return None


def _fetch_ray(args: list[tuple], desc: str) -> list[dict]:
    from dmlram.core.cluster import connect, gather

    task = connect().remote(num_cpus=1)(fetch_part)
    return gather([task.remote(*a) for a in args], desc=desc, unit="part")


def _fetch_local(args: list[tuple], desc: str) -> list[dict]:
    """One worker process per core (spawned: this process may hold threads that fork would
    copy mid-lock); one part alone runs here, without a pool."""
    from dmlram.core.progress import progress

    workers = min(len(args), available_cpus())
    with progress(total=len(args), desc=desc, unit="part") as bar:
        if workers <= 1:
            done = []
            for a in args:
                done.append(fetch_part(*a))
                bar.update(1)
            return done
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(fetch_part, *a) for a in args]
            try:
                for finished in as_completed(futures):
                    finished.result()  # the first error, raised as itself (it names the part and the fix)
                    bar.update(1)
            except BaseException:
                for f in futures:
                    f.cancel()
                raise
            return [f.result() for f in futures]
