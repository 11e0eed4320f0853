"""train_image@D-B: the image head on backbone B's features, out-of-fold on train, refit for val/test."""

import logging
from pathlib import Path

import torch

from dmlram.atomic import atomic_path
from dmlram.crossfit import crossfit, write_preds
from dmlram.cli import stage_main, stage_setup
from dmlram.errors import ContractError
from dmlram.features import read_features
from dmlram.image_model import ImageModel
from dmlram.training import log_curves
from dmlram.windows import read_windows

log = logging.getLogger("train_image")


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset", "backbone")
    d, b = args.dataset, args.backbone
    windows = read_windows(Path("data/windows") / d)
    emb, feat_info = read_features(Path("data/features") / d / f"{b}.parquet")
    if len(emb) <= windows.frame_rows.max():
        raise ContractError(f"data/features/{d}/{b}.parquet has {len(emb)} frames, the windows use {windows.frame_rows.max() + 1}; re-run `dvc repro`")
    model = ImageModel(emb, windows, params.image.head)
    preds, produced_by, final = crossfit(windows, model.fit, model.predict, params.seed, f"{d}/image-{b}")
    info = {"model": f"image-{b}", "dataset": d, "features": feat_info, "head": params.image.head.model_dump()}
    write_preds(Path("data/preds") / d / f"image-{b}.parquet", windows, preds, produced_by, info)
    with atomic_path(Path("data/models") / d / f"image-{b}.pt") as tmp:
        torch.save({"state_dict": final.state_dict(), "dim": emb.shape[1], "head": params.image.head.model_dump(),
                    "features": feat_info}, tmp)
    log_curves(Path("dvclive") / d / f"image-{b}", model.histories[params.seed])


if __name__ == "__main__":
    main()
