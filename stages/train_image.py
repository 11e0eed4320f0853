"""train_image@D: for every backbone B of `image.compare`, the image head on B's features,
out-of-fold on train, refit for val/test, `seeds` times (training replicates).

One process for every backbone: a head's fit (a few seconds here) costs about what starting a
process that imports torch does; the (backbone, replicate) fits run in forked workers, one per
core (`fit_replicates`). Each is trained exactly as alone (its own seeded fits, one thread), so
the files do not depend on which other backbones are compared, nor on the number of cores.
Replicate 0's refit is the head saved (and exported); every replicate's predictions are kept.
"""

import torch

from dmlram.core import layout, timing
from dmlram.core.atomic import atomic_path
from dmlram.core.cli import stage_main, stage_setup
from dmlram.core.parallel import available_cpus
from dmlram.data.features import FrameStore
from dmlram.data.preds import write_preds
from dmlram.data.windows import WindowStore, read_window_index
from dmlram.models.crossfit import crossfit_replicate, fit_replicates
from dmlram.models.image import ImageModel
from dmlram.models.training import log_curves


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d = args.dataset
    # As in fuse: with two threads, re-runs of the same stage differed in the last bits (seen on
    # the default run: other image-head predictions, other early-stopping epochs); one thread is
    # bitwise reproducible and the head is small.
    torch.set_num_threads(1)
    # the rows' episode/split/fold in memory; frame rows, targets and embeddings streamed from the parts
    index = read_window_index(layout.windows_dir(d))
    buffer = params.image.buffer_parts

    def stores(backbone: str, replicate: int):  # a random twin's replicate r reads its initialisation r
        store = WindowStore(layout.windows_dir(d), ["frame_rows", "target"], cache_parts=2 * buffer)
        return store, FrameStore(layout.features_dir(d, backbone, replicate), store, cache_parts=2 * buffer)

    def fit_head(backbone: str, replicate: int):
        name = layout.image_model(backbone)
        store, frames = stores(backbone, replicate)

        def keep(final) -> None:
            final.model.save(out / layout.model_path(d, name).name, info(backbone, frames, final.summary()))
            log_curves(layout.curves_dir(d, name), final, f"{d}/{name}")

        return crossfit_replicate(index, ImageModel(frames, store, params.image.head, buffer), seed=params.seed,
                                  replicate=replicate, label=f"{d}/{name}", keep=keep)

    def info(backbone: str, frames, refit: dict) -> dict:
        return {"model": layout.image_model(backbone), "dataset": d, "features": frames.info,
                "head": params.image.head.model_dump(), "refit": refit}

    for backbone in params.image.compare:  # every backbone's features are there, before any work or output
        for replicate in range(params.seeds):
            stores(backbone, replicate)
    with atomic_path(layout.image_dir(d), is_dir=True) as out:  # every head appears, or none
        results, seconds = fit_replicates(params.image.compare, params.seeds, fit_head)
        for backbone, replicates in results.items():
            model_info = info(backbone, stores(backbone, 0)[1], replicates[0].final)
            model_info["refit_replicates"] = [r.final for r in replicates]
            write_preds(out / layout.preds_path(d, layout.image_model(backbone)).name, index, replicates, model_info)
    timing.record(backbones=len(seconds), replicates=params.seeds, backbone_s=seconds,
                  workers=min(len(seconds) * params.seeds, available_cpus()))


if __name__ == "__main__":
    main()
