"""train_image@D: for every backbone B of `image.compare`, the image head on B's features,
out-of-fold on train, refit for val/test, `seeds` times (training replicates).

Batched: every (replicate, fold or refit) of a backbone is a member of one batched model
(`dmlram.models.image.fit_heads_batched`, `dmlram.models.ensemble`), each with its own seed,
rows, epoch order, dropout masks and early stopping, so a member is what it would be alone; the
backbones (one embedding width each) run in forked workers, one per core, on one thread each, so
the files do not depend on which other backbones are compared, nor on the number of cores.
Replicate 0's refit is the head saved (and exported); every replicate's predictions are kept.
"""

import torch

from dmlram.core import layout, timing
from dmlram.core.atomic import atomic_path
from dmlram.core.cli import stage_main, stage_setup
from dmlram.core.parallel import available_cpus, parallel_map
from dmlram.core.params import replicate_seed
from dmlram.data.features import FrameStore
from dmlram.data.preds import write_preds
from dmlram.data.windows import WindowStore, read_window_index
from dmlram.models.crossfit import assemble, crossfit_plan, lean
from dmlram.models.image import ImageModel, fit_heads_batched
from dmlram.models.training import log_curves


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d = args.dataset
    # As in fuse: with two threads, re-runs of the same stage differed in the last bits (seen on
    # the default run: other image-head predictions, other early-stopping epochs); one thread is
    # bitwise reproducible.
    torch.set_num_threads(1)
    # the rows' episode/split/fold in memory; frame rows, targets and embeddings streamed from the parts
    index = read_window_index(layout.windows_dir(d))
    buffer, hp = params.image.buffer_parts, params.image.head

    def model(backbone: str, replicate: int) -> ImageModel:  # a random twin's replicate r reads its initialisation r
        store = WindowStore(layout.windows_dir(d), ["frame_rows", "target"], cache_parts=2 * buffer)
        frames = FrameStore(layout.features_dir(d, backbone, replicate), store, cache_parts=2 * buffer)
        return ImageModel(frames, store, hp, buffer)

    def fit_backbone(backbone: str):
        """Every replicate's cross-fit of `backbone`'s head, as one batched fit: (results, seconds)."""
        import time

        start = time.perf_counter()
        plans = [crossfit_plan(index, replicate_seed(params.seed, r)) for r in range(params.seeds)]
        models = [model(backbone, r) for r in range(params.seeds)]
        done = fit_heads_batched([(m, f) for m, plan in zip(models, plans) for f in plan], hp)
        results, at = [], 0
        for r, plan in enumerate(plans):
            mine, at = done[at:at + len(plan)], at + len(plan)
            results.append(assemble(index, plan, [p for _, p in mine], [f for f, _ in mine],
                                    label=f"{d}/{layout.image_model(backbone)} replicate {r}"))
        return results, models[0].frames.info, round(time.perf_counter() - start, 3)

    def info(backbone: str, features: dict, refit: dict) -> dict:
        return {"model": layout.image_model(backbone), "dataset": d, "features": features,
                "head": hp.model_dump(), "refit": refit}

    for backbone in params.image.compare:  # every backbone's features are there, before any work or output
        for replicate in range(params.seeds):
            model(backbone, replicate)
    with atomic_path(layout.image_dir(d), is_dir=True) as out:  # every head appears, or none
        fitted = dict(zip(params.image.compare, parallel_map(fit_backbone, params.image.compare)))
        for backbone, (replicates, features, _) in fitted.items():
            name = layout.image_model(backbone)
            final = replicates[0].final
            final.model.save(out / layout.model_path(d, name).name, info(backbone, features, final.summary()))
            log_curves(layout.curves_dir(d, name), final, f"{d}/{name}")
            lean_replicates = [lean(r) for r in replicates]
            model_info = info(backbone, features, lean_replicates[0].final)
            model_info["refit_replicates"] = [r.final for r in lean_replicates]
            write_preds(out / layout.preds_path(d, name).name, index, lean_replicates, model_info)
    timing.record(backbones=len(fitted), replicates=params.seeds, backbone_s={b: s for b, (_, _, s) in fitted.items()},
                  members_per_backbone=params.seeds * (len(set(index.fold[index.mask("train")].tolist())) + 1),
                  workers=min(len(fitted), available_cpus()))


if __name__ == "__main__":
    main()
