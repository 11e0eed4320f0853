"""train_image@D-B: the image head on backbone B's features, out-of-fold on train, refit for val/test."""

import torch

from dmlram import layout
from dmlram.cli import stage_main, stage_setup
from dmlram.crossfit import crossfit, write_preds
from dmlram.features import FrameStore
from dmlram.image_model import ImageModel
from dmlram.training import log_curves
from dmlram.windows import read_windows


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset", "backbone")
    d, name = args.dataset, layout.image_model(args.backbone)
    # As in fuse: with two threads, re-runs of the same stage differed in the last bits (seen on
    # the default run: other image-head predictions, other early-stopping epochs); one thread is
    # bitwise reproducible and the head is small.
    torch.set_num_threads(1)
    windows = read_windows(layout.windows_dir(d))
    buffer = params.image.buffer_parts
    store = FrameStore(layout.features_dir(d, args.backbone), windows, cache_parts=2 * buffer)
    model = ImageModel(store, windows, params.image.head, buffer)
    result = crossfit(windows, model.fit, model.predict, seed=params.seed, label=f"{d}/{name}")
    info = {"model": name, "dataset": d, "features": store.info, "head": params.image.head.model_dump(),
            "refit": result.final.summary()}
    write_preds(layout.preds_path(d, name), windows, result, info)
    result.final.model.save(layout.model_path(d, name), info)
    log_curves(layout.curves_dir(d, name), result.final, f"{d}/{name}")


if __name__ == "__main__":
    main()
