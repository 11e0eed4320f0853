"""fuse@D-B-R: the late-fusion CNN over image-B and state-R predictions."""

from pathlib import Path

import torch

from dmlram.atomic import atomic_path
from dmlram.crossfit import crossfit, read_preds, write_preds
from dmlram.cli import stage_main, stage_setup
from dmlram.fusion import FusionModel
from dmlram.training import log_curves
from dmlram.windows import read_windows


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset", "backbone", "regressor")
    d, b, r = args.dataset, args.backbone, args.regressor
    # The model is tiny: one thread is as fast, and two made runs differ in the last bits, which
    # early stopping then amplified (up to 0.01 in test MSE between identical runs).
    torch.set_num_threads(1)
    windows = read_windows(Path("data/windows") / d)
    image_pred, image_info = read_preds(Path("data/preds") / d / f"image-{b}.parquet", windows)
    state_pred, _ = read_preds(Path("data/preds") / d / f"state-{r}.parquet", windows)
    model = FusionModel(image_pred, state_pred, windows, params.fusion)
    preds, produced_by, final = crossfit(windows, model.fit, model.predict, params.seed, f"{d}/fusion-{b}+{r}")
    name = f"fusion-{b}+{r}"
    info = {"model": name, "dataset": d, "inputs": [f"image-{b}", f"state-{r}"],
            "trained_on": "out-of-fold predictions of the train episodes", "features": image_info["features"]}
    write_preds(Path("data/preds") / d / f"{name}.parquet", windows, preds, produced_by, info)
    with atomic_path(Path("data/models") / d / f"{name}.pt") as tmp:
        torch.save({"state_dict": final.state_dict(), "fusion": params.fusion.model_dump()}, tmp)
    log_curves(Path("dvclive") / d / name, model.histories[params.seed])


if __name__ == "__main__":
    main()
