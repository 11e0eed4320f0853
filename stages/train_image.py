"""train_image@D-B: the image head on backbone B's features, out-of-fold on train, refit for val/test."""

import torch

from dmlram import layout
from dmlram.cli import stage_main, stage_setup
from dmlram.crossfit import crossfit, write_preds
from dmlram.features import FrameStore
from dmlram.image_model import ImageModel
from dmlram.training import log_curves
from dmlram.windows import WindowStore, read_window_index


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset", "backbone")
    d, name = args.dataset, layout.image_model(args.backbone)
    # As in fuse: with two threads, re-runs of the same stage differed in the last bits (seen on
    # the default run: other image-head predictions, other early-stopping epochs); one thread is
    # bitwise reproducible and the head is small.
    torch.set_num_threads(1)
    # the rows' episode/split/fold in memory; frame rows, targets and embeddings streamed from the parts
    index = read_window_index(layout.windows_dir(d))
    buffer = params.image.buffer_parts
    windows = WindowStore(layout.windows_dir(d), ["frame_rows", "target"], cache_parts=2 * buffer)
    frames = FrameStore(layout.features_dir(d, args.backbone), windows, cache_parts=2 * buffer)
    model = ImageModel(frames, windows, params.image.head, buffer)
    result = crossfit(index, model.fit, model.predict, seed=params.seed, label=f"{d}/{name}")
    info = {"model": name, "dataset": d, "features": frames.info, "head": params.image.head.model_dump(),
            "refit": result.final.summary()}
    write_preds(layout.preds_path(d, name), index, result, info)
    result.final.model.save(layout.model_path(d, name), info)
    log_curves(layout.curves_dir(d, name), result.final, f"{d}/{name}")


if __name__ == "__main__":
    main()
