"""fuse@D: the late-fusion CNN over image-B and state-R predictions, for every compared pair (B, R).

One process fits every pair: each fit takes about a second and a half here, less than a process
importing torch (one fuse stage per pair spent ~5 s of its ~6 s before its first epoch). A pair
is trained exactly as alone (same seed, one thread), so its files do not depend on the others.
"""

import time

import torch

from dmlram import layout, timing
from dmlram.arrow import from_fixed_list
from dmlram.atomic import atomic_path
from dmlram.cli import stage_main, stage_setup
from dmlram.crossfit import crossfit, read_preds, write_preds
from dmlram.fusion import FusionModel
from dmlram.training import log_curves
from dmlram.windows import read_window_columns, read_window_index


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d = args.dataset
    # The model is tiny: one thread is as fast, and two made runs differ in the last bits, which
    # early stopping then amplified (up to 0.01 in test MSE between identical runs).
    torch.set_num_threads(1)
    # late fusion reads predictions only: it holds them, the rows' targets and their index
    windows = read_window_index(layout.windows_dir(d))
    target = from_fixed_list(read_window_columns(layout.windows_dir(d), ["target"])["target"])
    image = {b: read_preds(layout.preds_path(d, layout.image_model(b)), windows) for b in params.image.compare}
    state = {r: read_preds(layout.preds_path(d, layout.state_model(r)), windows)[0] for r in params.state.compare}
    seconds = {}
    # all pairs appear together or not at all
    with atomic_path(layout.fusion_dir(d), is_dir=True) as out:
        for b, (image_pred, image_info) in image.items():
            for r, state_pred in state.items():
                start = time.perf_counter()
                name = layout.fusion_model(b, r)
                model = FusionModel(image_pred, state_pred, target, params.fusion)
                result = crossfit(windows, model.fit, model.predict, seed=params.seed, label=f"{d}/{name}")
                info = {"model": name, "dataset": d, "inputs": [layout.image_model(b), layout.state_model(r)],
                        "trained_on": "out-of-fold predictions of the train episodes", "features": image_info["features"],
                        "fusion": params.fusion.model_dump(), "refit": result.final.summary()}
                write_preds(out / layout.preds_path(d, name).name, windows, result, info)
                result.final.model.save(out / layout.model_path(d, name).name, info)
                log_curves(layout.curves_dir(d, name), result.final, f"{d}/{name}")
                seconds[layout.pair(b, r)] = round(time.perf_counter() - start, 3)
    timing.record(pairs=len(seconds), pair_s=seconds)


if __name__ == "__main__":
    main()
