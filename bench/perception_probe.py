"""Can the frozen backbone's maps say where the named object is? A probe of the spatial variant's
perception, apart from control: the spatial head (`dmlram.models.spatial`: the 1x1 convolution,
the spatial softmax and, where the instructions vary, FiLM from the instruction), fitted with the
project's protocol to predict the named object's start position (x, y on the table: the task
features the privileged control reads), and apart from it the place target's (a single disc on
the table, which needs no instruction) and, on the two-object scene, both objects' (no
instruction to ground), instead of the action, from the frames alone (the state
input zeroed, so the arm's motion toward the object cannot tell it), on each episode's first
EARLY steps (before the arm reaches the object and moves it).

    cd <a project after `dvc repro`> && PYTHONPATH=src python <this repo>/bench/perception_probe.py \\
        [--datasets sim_kuka sim_bridge] [--json PATH]

Reported per dataset: the test episodes' mean error (cm) of the probe and of the train mean (what
no perception gives), and R^2 per axis. The backbone, weights and head are the default's
(`spatial.*`, `image.weights`). Numbers depend on the CPU only through time (named in the output).
"""

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from repro import cpu_name, report  # noqa: E402

EARLY = 10  # steps from each episode's start: the expert reaches the object at ~14
# what is probed, as columns of the task features (`Scene.task_features`): the named object's
# start x, y, and the place target's x, y (one disc on the table: no instruction needed to say which)
WHAT = {"object": slice(0, 2), "target": slice(5, 7)}
# and where a scene has two objects, both objects' start x, y (the one with the smaller y first),
# replayed from each episode's sim index: what the frames show, with no instruction to ground
BOTH = "both_objects"


def both_objects(cfg, raw_dir, episode: np.ndarray) -> np.ndarray:
    """(N, 4): per window row, its episode's two objects' start x, y, the one with the smaller y first."""
    from dmlram.data.contract import read_index
    from dmlram.sources.scene import Scene
    from dmlram.sources.tasks import episode_rng, parse_source_id

    info = {int(e["episode"]): e for e in read_index(raw_dir)["episode_info"]}
    scene, where = Scene.of(cfg), {}
    try:
        for e in sorted(set(episode.tolist())):
            _, seed, index = parse_source_id(info[e]["source_id"])
            scene.start_episode(episode_rng(seed, index))
            xy = sorted((tuple(scene._obj_pos(b)[:2]) for b in scene.objects), key=lambda p: p[1])
            where[e] = np.ravel(xy)
    finally:
        scene.close()
    return np.stack([where[e] for e in episode.tolist()]).astype(np.float32)


def probe(d: str, params, what: str) -> dict:
    import torch

    from dmlram.core import layout
    from dmlram.data.contract import read_index
    from dmlram.data.language import Instructions, not_run_reason
    from dmlram.data.windows import read_windows
    from dmlram.features.maps import MapEmbedder
    from dmlram.models.privileged import task_rows
    from dmlram.models.spatial import Maps, SpatialModel, dataset_maps

    torch.set_num_threads(1)  # as train_spatial
    b = params.spatial.backbone
    embedder = MapEmbedder(b, params.image.weights_for(b), read_index(layout.raw_dir(d))["image_shape"][:2], params.seed)
    maps = dataset_maps(layout.raw_dir(d), embedder)
    windows = read_windows(layout.windows_dir(d))
    if what == BOTH:
        where = both_objects(params.dataset(d), layout.raw_dir(d), windows.episode)
    else:
        where = task_rows(layout.raw_dir(d), windows.episode)[:, WHAT[what]]  # (m)
    early = windows.step < EARLY
    rows = {s: np.flatnonzero(windows.mask(s) & early) for s in ("train", "val", "test")}
    mean, std = where[rows["train"]].mean(axis=0), where[rows["train"]].std(axis=0)
    probed = dataclasses.replace(windows, target=((where - mean) / std).astype(np.float32),
                                 state=np.zeros_like(windows.state))  # the frames alone
    language = None
    if what == "object" and not_run_reason(layout.language_dir(d)) is None:  # two objects: the instruction says which
        language = Instructions(layout.language_dir(d), params.language.encoder).for_windows(windows.frame_rows)
    model = SpatialModel(Maps(maps), probed, params.spatial, language)
    fitted = model.fit(rows["train"], rows["val"], params.seed)
    test = rows["test"]
    predicted = model.predict(fitted, test) * std + mean
    error = np.linalg.norm((predicted - where[test]).reshape(len(test), -1, 2), axis=2).mean(axis=1)  # per object, averaged
    baseline = np.linalg.norm((mean - where[test]).reshape(len(test), -1, 2), axis=2).mean(axis=1)
    r2 = 1 - ((predicted - where[test]) ** 2).sum(axis=0) / ((where[test] - where[test].mean(axis=0)) ** 2).sum(axis=0)
    return {"backbone": b, "map_shape": list(embedder.shape), "reads_instruction": language is not None,
            "rows": {s: int(len(r)) for s, r in rows.items()}, "epochs": len(fitted.history),
            "test_error_cm": {"probe": round(float(error.mean()) * 100, 2), "train_mean": round(float(baseline.mean()) * 100, 2)},
            "test_r2": [round(float(v), 3) for v in r2], "r2_columns": "x, y of each object probed, in order"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", nargs="+", default=["sim_kuka", "sim_bridge"])
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    from dmlram.core.params import load_params

    params = load_params()
    start = time.perf_counter()
    result = {"cpu": cpu_name(), "command": "PYTHONPATH=src python bench/perception_probe.py " + " ".join(sys.argv[1:]),
              "early_steps": EARLY, "probes": {
                  f"{d}/{w}": probe(d, params, w) for d in args.datasets
                  for w in (*WHAT, *((BOTH,) if params.dataset(d).scene == "bridge" else ()))}}
    report(result, start, args.json)


if __name__ == "__main__":
    main()
