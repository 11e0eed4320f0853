"""fuse@D-B-R: the late-fusion CNN over image-B and state-R predictions."""

import torch

from dmlram import layout
from dmlram.arrow import from_fixed_list
from dmlram.cli import stage_main, stage_setup
from dmlram.crossfit import crossfit, read_preds, write_preds
from dmlram.fusion import FusionModel
from dmlram.training import log_curves
from dmlram.windows import read_window_columns, read_window_index


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset", "backbone", "regressor")
    d, b, r = args.dataset, args.backbone, args.regressor
    name = layout.fusion_model(b, r)
    # The model is tiny: one thread is as fast, and two made runs differ in the last bits, which
    # early stopping then amplified (up to 0.01 in test MSE between identical runs).
    torch.set_num_threads(1)
    # late fusion reads predictions only: it holds them, the rows' targets and their index
    windows = read_window_index(layout.windows_dir(d))
    target = from_fixed_list(read_window_columns(layout.windows_dir(d), ["target"])["target"])
    image_pred, image_info = read_preds(layout.preds_path(d, layout.image_model(b)), windows)
    state_pred, _ = read_preds(layout.preds_path(d, layout.state_model(r)), windows)
    model = FusionModel(image_pred, state_pred, target, params.fusion)
    result = crossfit(windows, model.fit, model.predict, seed=params.seed, label=f"{d}/{name}")
    info = {"model": name, "dataset": d, "inputs": [layout.image_model(b), layout.state_model(r)],
            "trained_on": "out-of-fold predictions of the train episodes", "features": image_info["features"],
            "fusion": params.fusion.model_dump(), "refit": result.final.summary()}
    write_preds(layout.preds_path(d, name), windows, result, info)
    result.final.model.save(layout.model_path(d, name), info)
    log_curves(layout.curves_dir(d, name), result.final, f"{d}/{name}")


if __name__ == "__main__":
    main()
