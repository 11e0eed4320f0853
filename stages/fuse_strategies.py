"""fuse_strategies@D-B: the other fusion strategies of `fusion.compare` (early, hybrid) for
backbone B and the headline regressor, beside the late fusion that fuse@D-B-R trains."""

import torch

from dmlram import layout
from dmlram.atomic import atomic_path
from dmlram.cli import stage_main, stage_setup
from dmlram.crossfit import crossfit, read_preds, write_preds
from dmlram.features import FrameStore
from dmlram.fusion import EarlyFusionModel, HybridFusionModel
from dmlram.training import log_curves
from dmlram.windows import WindowStore, read_window_index


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset", "backbone")
    d, b, r = args.dataset, args.backbone, params.state.regressor
    torch.set_num_threads(1)  # small models: one thread is as fast and bitwise reproducible
    # the rows' episode/split/fold in memory; frame rows, states, targets and embeddings streamed
    index = read_window_index(layout.windows_dir(d))
    buffer = params.image.buffer_parts
    windows = WindowStore(layout.windows_dir(d), ["frame_rows", "state", "target"], cache_parts=2 * buffer)
    frames = FrameStore(layout.features_dir(d, b), windows, cache_parts=2 * buffer)
    out = layout.strategies_dir(d, b)
    # with fusion.compare: [late] there is nothing to fit, but DVC still expects both outputs
    layout.strategy_curves_dir(d, b).mkdir(parents=True, exist_ok=True)
    with atomic_path(out, is_dir=True) as tmp:
        for strategy in [s for s in params.fusion.compare if s != "late"]:
            if strategy == "early":
                model = EarlyFusionModel(frames, windows, params.fusion, buffer)
                inputs = [f"features {b}", "state window"]
            else:
                image_pred, _ = read_preds(layout.preds_path(d, layout.image_model(b)), index)
                state_pred, _ = read_preds(layout.preds_path(d, layout.state_model(r)), index)
                model = HybridFusionModel(image_pred, state_pred, frames, windows, params.fusion, buffer)
                inputs = [layout.image_model(b), layout.state_model(r), f"features {b}", "state window"]
            name = f"{strategy}-{b}" if strategy == "early" else f"{strategy}-{b}+{r}"
            result = crossfit(index, model.fit, model.predict, seed=params.seed, label=f"{d}/{name}")
            info = {"model": name, "strategy": strategy, "dataset": d, "inputs": inputs, "features": frames.info,
                    "fusion": params.fusion.model_dump(), "refit": result.final.summary()}
            write_preds(tmp / f"{strategy}.parquet", index, result, info)
            result.final.model.save(tmp / f"{strategy}.pt", info)
            log_curves(layout.strategy_curves_dir(d, b) / strategy, result.final, f"{d}/{name}")


if __name__ == "__main__":
    main()
