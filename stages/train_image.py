"""train_image@D: for every backbone B of `image.compare`, the image head on B's features,
out-of-fold on train, refit for val/test.

One process for every backbone: a head's fit (a few seconds here) costs about what starting a
process that imports torch does; the heads are fitted in forked workers, one per core
(`fork_map`). Each head is trained exactly as alone (its own seeded fits, one thread), so its
files do not depend on which other backbones are compared, nor on the number of cores.
"""

import time

import torch

from dmlram.core import layout, timing
from dmlram.core.atomic import atomic_path
from dmlram.core.cli import stage_main, stage_setup
from dmlram.data.features import FrameStore
from dmlram.data.windows import WindowStore, read_window_index
from dmlram.models.crossfit import crossfit, write_preds
from dmlram.models.image import ImageModel
from dmlram.models.parallel import available_cpus, fork_map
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

    def fit_head(backbone: str) -> float:
        start = time.perf_counter()
        name = layout.image_model(backbone)
        store = WindowStore(layout.windows_dir(d), ["frame_rows", "target"], cache_parts=2 * buffer)
        frames = FrameStore(layout.features_dir(d, backbone), store, cache_parts=2 * buffer)
        model = ImageModel(frames, store, params.image.head, buffer)
        result = crossfit(index, model.fit, model.predict, seed=params.seed, label=f"{d}/{name}")
        info = {"model": name, "dataset": d, "features": frames.info, "head": params.image.head.model_dump(),
                "refit": result.final.summary()}
        write_preds(out / layout.preds_path(d, name).name, index, result, info)
        result.final.model.save(out / layout.model_path(d, name).name, info)
        log_curves(layout.curves_dir(d, name), result.final, f"{d}/{name}")
        return round(time.perf_counter() - start, 3)

    with atomic_path(layout.image_dir(d), is_dir=True) as out:  # every head appears, or none
        seconds = dict(zip(params.image.compare, fork_map(fit_head, params.image.compare)))
    timing.record(backbones=len(seconds), backbone_s=seconds, workers=min(len(seconds), available_cpus()))


if __name__ == "__main__":
    main()
