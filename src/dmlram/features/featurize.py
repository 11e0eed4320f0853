"""featurize: embed every frame of a dataset once with a frozen backbone (the files it writes are
described in dmlram.data.features).

Two engines give the same features, through the same reader of the steps parts
(`decoded_parts`); `dmlram.core.cluster.engine_from_env` picks one (local on one machine, Ray on
a cluster). `ray` hands the parts to an actor pool with Ray Data (one actor per GPU; on CPUs up
to MAX_CPU_ACTORS_PER_NODE per node, sharing its cores), each actor reading and decoding the
parts it is given, so the same stage runs on every node of a cluster. `local` hands them to
worker processes of one thread each on CPUs (`dmlram.core.parallel`), and on a GPU runs them in
this process, a thread decoding ahead of the model (`read_ahead`).
Every batch has exactly `batch_size` rows (the last one padded), so a frame's embedding does
not depend on which frames share its batch, and the engines agree bit for bit at the same torch
thread count (across thread counts a backbone whose reductions torch splits over threads, e.g.
VGG16's fully connected layers, moves in the last bits: <= 3e-7 measured). This module does not
import torch: with the ray engine only the actors do.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from queue import Full, Queue

import numpy as np
import psutil
import pyarrow.parquet as pq

from dmlram.core import layout, timing
from dmlram.core.atomic import atomic_path, write_json
from dmlram.core.errors import ContractError, DmlramError
from dmlram.core.progress import progress
from dmlram.data.contract import decode_image, part_paths, read_meta
from dmlram.data.features import META_KEY, features_table

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class EmbedJob:
    """Everything needed to build the embedder anywhere (a Ray actor re-builds it from this)."""

    backbone: str
    weights: str
    input_size: int | None
    precision: str
    device: str
    seed: int
    batch_size: int = 32
    compile: str = "auto"
    feature_dtype: str = "float32"

    def embedder(self, frames: int, threads: int | None = None):
        import torch

        from dmlram.features.embedder import Embedder

        if threads:
            torch.set_num_threads(threads)
        e = Embedder(self.backbone, self.weights, self.input_size, self.precision, self.device, self.seed)
        e.prepare(frames, self.batch_size, self.compile)
        return e


class FeaturesWriter:
    """Collect embeddings in global row order and write each features part as it fills; the
    whole directory appears atomically when `close` completes."""

    def __init__(self, out_dir, raw_meta: dict, feature_dtype: str, extra: dict):
        self.parts = raw_meta["parts"]
        self.feature_dtype = feature_dtype
        self.extra = extra  # facts of the run, added to the embedder's description
        self.info: dict | None = None
        self._ctx = atomic_path(Path(out_dir), is_dir=True)
        self.tmp = self._ctx.__enter__()
        self.current, self.pending, self.rows = 0, [], 0

    def describe(self, info: dict) -> None:
        """The embedder's description, needed before the first part is written (each part carries it)."""
        self.info = {**info, **self.extra}

    def add(self, episode: np.ndarray, step: np.ndarray, embedding: np.ndarray) -> None:
        if not np.isfinite(embedding).all():
            raise ContractError(f"non-finite embedding at frames {self.rows}..{self.rows + len(embedding) - 1}")
        self.pending.append((episode, step, embedding))
        self.rows += len(embedding)
        self._flush()

    def _flush(self) -> None:
        while self.current < len(self.parts):
            part = self.parts[self.current]
            held = sum(len(e) for _, _, e in self.pending)
            if held < part["rows"]:
                return
            cat = [np.concatenate(c) for c in zip(*self.pending)]
            n = part["rows"]
            table = features_table(cat[0][:n], cat[1][:n], cat[2][:n], self.feature_dtype)
            pq.write_table(table.replace_schema_metadata({META_KEY: json.dumps(self.info)}), self.tmp / part["file"])
            self.pending = [(cat[0][n:], cat[1][n:], cat[2][n:])] if held > n else []
            self.current += 1

    def close(self, info: dict) -> None:
        """Write meta.json with the final description (on a mixed cluster it names every kind of
        hardware that embedded a frame) and publish the folder."""
        if self.current != len(self.parts) or self.pending:
            raise ContractError(f"featurize produced {self.rows} embeddings for {sum(p['rows'] for p in self.parts)} frames")
        write_json(self.tmp / layout.INDEX_FILE, {"info": {**info, **self.extra},
                                            "parts": [{"file": p["file"], "rows": p["rows"]} for p in self.parts]})
        self._ctx.__exit__(None, None, None)

    def abort(self, exc: BaseException) -> None:
        try:
            self._ctx.__exit__(type(exc), exc, None)
        except BaseException:
            pass


def featurize(raw_dir, out_dir, job: EmbedJob, engine: str = "local") -> dict:
    """Embed every frame of raw_dir's parts into out_dir's parts; returns the metadata and speed."""
    meta = read_meta(raw_dir)
    n = meta["steps"]
    writer = FeaturesWriter(out_dir, meta, job.feature_dtype, {"dataset": meta["dataset"], "frames": n,
                                                              "batch_size": job.batch_size, "feature_dtype": job.feature_dtype})
    start = time.perf_counter()
    try:
        if engine == "local":
            info, peak_rss = _embed_local(raw_dir, meta, job, writer)
        else:
            info, peak_rss = _embed_ray(raw_dir, meta, job, writer)
        seconds = time.perf_counter() - start
        writer.close(info)
        info = {**info, **writer.extra}
    except BaseException as exc:
        writer.abort(exc)
        raise
    speed = {"frames": n, "engine": engine, "embed_s": round(seconds, 3), "frames_per_s": round(n / seconds, 2) if seconds else None,
             "compiled": info["execution"]["compiled"]}
    # local: this process's peak, sampled after every batch (it does all the work); ray: the
    # driver's RSS at the end, which leaves out the actors' memory (bench/scale.py measures that)
    speed["peak_rss_mib" if engine == "local" else "driver_rss_mib"] = round(peak_rss / 2**20, 1)
    timing.record(**speed)
    log.info("%s/%s: %d frames at %.1f frames/s via %s (%s on %s, %s weights, %s)", meta["dataset"], job.backbone, n,
             speed["frames_per_s"] or 0, engine, info["precision"], info["hardware"], info["weights_used"],
             "compiled" if speed["compiled"] else "eager")
    return {**info, **speed}


def _embed_local(raw_dir, meta: dict, job: EmbedJob, writer: FeaturesWriter) -> tuple[dict, int]:
    """On CPUs the parts go to worker processes of one thread each, one per core (VGG16 at 64 px
    on 2 cores: ~1.4x the frames/s of one process of two threads, bench/results), so the features
    are the same bytes on any number of cores; on a GPU, or where the backbone is compiled (each
    worker would compile it again), this process, a thread decoding ahead."""
    from dmlram.core.parallel import available_cpus, parallel_imap

    parts = _part_list(raw_dir, meta)
    embedder = job.embedder(meta["steps"])
    workers = 1 if embedder.device.type != "cpu" or embedder.compiled else min(available_cpus(), len(parts))
    timing.record(workers=workers)
    writer.describe(embedder.describe())
    proc = psutil.Process()
    peak_rss = proc.memory_info().rss
    with progress(total=meta["steps"], desc=f"featurize {meta['dataset']}/{job.backbone}", unit="frame") as bar:
        if workers > 1:  # the embedder is built here, before the fork: the workers share its weights
            def embed_part(part: dict) -> list[tuple]:
                return list(embedded_batches(embedder, [part], job.batch_size))

            for batches in parallel_imap(embed_part, parts, workers):
                for episode, step, emb in batches:
                    writer.add(episode, step, emb)
                    bar.update(len(emb))
                peak_rss = max(peak_rss, _tree_rss(proc))
        else:
            for episode, step, emb in embedded_batches(embedder, parts, job.batch_size, ahead=True):
                writer.add(episode, step, emb)
                bar.update(len(emb))
                peak_rss = max(peak_rss, proc.memory_info().rss)
    return embedder.describe(), peak_rss


def _tree_rss(proc: psutil.Process) -> int:
    """RSS of this process and its workers (their shared weights counted in each: an upper bound)."""
    total = 0
    for p in [proc, *proc.children()]:
        try:
            total += p.memory_info().rss
        except psutil.Error:  # a worker that has just exited
            pass
    return total


def embedded_batches(embedder, parts: Iterable[dict], batch_size: int, ahead: bool = False) -> Iterator[tuple]:
    """(episode, step, embedding) of each batch of `decoded_parts`: what both engines embed (the
    local engine's workers a part each, the Ray engine's actors what they are given). `ahead`:
    decode in a thread ahead of the model (on a GPU it overlaps the device's work; on CPUs a
    thread beside a single-threaded model measured slower, as did one beside two threads)."""
    batches = decoded_parts(parts, batch_size)
    for b in read_ahead(batches) if ahead else batches:
        yield b["episode"], b["step"], embedder.embed(_nchw(b["frames"]))


def _part_list(raw_dir, meta: dict) -> list[dict]:
    return [{"path": str(p.resolve()), "first_row": e["first_row"]} for p, e in zip(part_paths(raw_dir, meta), meta["parts"])]


def _nchw(frames: np.ndarray):
    import torch

    return torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2)


def decoded_parts(parts: Iterable[dict], batch_size: int) -> Iterator[dict]:
    """Decoded frames of steps parts ({path, first_row} each, in row order): uint8 NHWC `frames`
    with their `episode` and `step` keys, `batch_size` rows at a time, no batch spanning two parts
    (so each part is batched the same way in one process or many)."""
    for part in parts:
        path, row = part["path"], int(part["first_row"])
        for rows in pq.ParquetFile(path).iter_batches(batch_size=batch_size, columns=["episode", "step", "image"]):
            images = rows.column("image").to_pylist()
            try:
                frames = np.stack([decode_image(b) for b in images])
            except Exception:
                bad = next(i for i, b in enumerate(images) if _undecodable(b))
                raise ContractError(f"{path}: the image of row {row + bad} (episode {rows.column('episode')[bad]}, step "
                                    f"{rows.column('step')[bad]}) cannot be decoded; re-create it with "
                                    "`dvc repro --force fetch`") from None
            row += len(images)
            yield {"episode": rows.column("episode").to_numpy(), "step": rows.column("step").to_numpy(), "frames": frames}


def _undecodable(data: bytes) -> bool:
    try:
        decode_image(data)
        return False
    except Exception:
        return True


def read_ahead(items: Iterator, depth: int = 2) -> Iterator:
    """`items`, produced by a thread up to `depth` ahead of the consumer (Parquet reads and PIL
    decodes release the GIL, so the model does not wait for them); an error in the thread is
    raised here, and the thread stops when the consumer does."""
    queue: Queue = Queue(maxsize=depth)
    stop = threading.Event()
    end = object()

    def offer(item) -> bool:
        """Put unless the consumer has gone (then False)."""
        while not stop.is_set():
            try:
                queue.put(item, timeout=0.1)
                return True
            except Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not offer(item):
                    return
            offer(end)
        except BaseException as exc:  # handed to the consumer
            offer(exc)

    thread = threading.Thread(target=produce, name="read-ahead", daemon=True)
    thread.start()
    try:
        while (item := queue.get()) is not end:
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join()


OUTPUT_ROWS = 256  # embeddings per block from an actor to the driver (bounded object-store use)


MAX_CPU_ACTORS_PER_NODE = 4  # model copies per CPU node (memory: VGG16 is ~0.5 GB each)


class EmbedActor:
    """A Ray Data actor: builds the embedder once, then reads and decodes each steps part it is
    given (decoded_parts, as the local engine does) and yields its embeddings OUTPUT_ROWS at a
    time. The first row of each output block carries the embedder's description (the driver
    records it). A user error while building (e.g. weights of another
    architecture) is raised on the first part: Ray reports a failed actor constructor only as
    text, a failed batch as the error."""

    def __init__(self, job: EmbedJob, frames: int, threads: int):
        self.error = None
        self.batch_size = job.batch_size
        try:
            self.embedder = job.embedder(frames, threads)
            self.description = json.dumps(self.embedder.describe())
            self.on_gpu = self.embedder.device.type == "cuda"
        except DmlramError as exc:
            self.error = exc

    def __call__(self, parts: dict) -> Iterator[dict]:
        if self.error is not None:
            raise self.error
        items = [{"path": p, "first_row": r} for p, r in zip(parts["path"], parts["first_row"])]
        held: list[tuple] = []
        for batch in embedded_batches(self.embedder, items, self.batch_size, ahead=self.on_gpu):
            held.append(batch)
            if sum(len(h[0]) for h in held) >= OUTPUT_ROWS:
                yield self._block(held)
                held = []
        if held:
            yield self._block(held)

    def _block(self, held: list[tuple]) -> dict:
        episode, step, emb = (np.concatenate(c) for c in zip(*held))
        described = np.full(len(emb), "", dtype=object)
        described[0] = self.description
        return {"episode": episode, "step": step, "embedding": emb, "described": described}


def _embed_ray(raw_dir, meta: dict, job: EmbedJob, writer: FeaturesWriter) -> tuple[dict, int]:
    from dmlram.core.cluster import data_context, node_cpus, unwrap

    ctx = data_context()
    ctx.execution_options.preserve_order = True  # the parts are written in row order as they fill
    import ray
    import ray.data

    cpus = node_cpus()
    gpus = int(ray.cluster_resources().get("GPU", 0)) if job.device != "cpu" else 0
    nodes = max(1, sum(1 for n in ray.nodes() if n.get("Alive") and n["Resources"].get("CPU", 0) > 0))
    # On CPUs: a few actors per node, each with its share of the cores (one per core on a small
    # node), rather than one actor whose torch spreads over every core: at 64 px on 2 cores two
    # single-threaded actors embed ~20% faster than one with 2 threads (measured, README). They
    # may reserve every CPU (ray#44687 is read tasks starved by actors; here there are none: an
    # actor reads its own parts), and Ray's threads-per-reservation is then what torch gets.
    per_node = min(cpus, MAX_CPU_ACTORS_PER_NODE)
    threads = cpus // per_node
    pool = ray.data.ActorPoolStrategy(size=gpus or nodes * per_node)
    # the parts are listed, not globbed: ray.data.read_parquet costs seconds of file listing and
    # metadata reads per run here
    parts = _part_list(raw_dir, meta)
    ds = ray.data.from_items(parts, override_num_blocks=len(parts))
    ds = ds.map_batches(EmbedActor, fn_constructor_kwargs={"job": job, "frames": meta["steps"], "threads": threads},
                        batch_size=1, batch_format="numpy", compute=pool, num_cpus=1 if gpus else threads,
                        num_gpus=1 if gpus else None)
    descriptions = set()
    with progress(total=meta["steps"], desc=f"featurize {meta['dataset']}/{job.backbone} (ray)", unit="frame") as bar:
        try:
            for batch in ds.iter_batches(batch_size=None, batch_format="numpy"):
                descriptions.update(d for d in batch["described"] if d)
                if writer.info is None:
                    writer.describe(json.loads(next(iter(descriptions))))
                writer.add(batch["episode"], batch["step"], batch["embedding"])
                bar.update(len(batch["episode"]))
        except Exception as exc:
            raise unwrap(exc) from None
    infos = [json.loads(d) for d in sorted(descriptions)]
    info = infos[0]
    hardware_seen = sorted({i["hardware"] for i in infos})
    if len(hardware_seen) > 1:  # a mixed cluster: every kind of machine that embedded a frame
        info["hardware"] = " + ".join(hardware_seen)
    return info, psutil.Process().memory_info().rss
