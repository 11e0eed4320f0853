"""fuse_strategies@D: the other fusion strategies of `fusion.compare` (early, hybrid) for every
backbone B of `image.compare` and the headline regressor, beside the late fusion of fuse@D.

One process for every backbone, as in train_image and fuse, the (backbone, strategy) fits in
forked workers, one per core (`fork_map`); each strategy is trained exactly as alone (its own
seeded fits, one thread).
"""

import time

import torch

from dmlram.core import layout, timing
from dmlram.core.atomic import atomic_path
from dmlram.core.cli import stage_main, stage_setup
from dmlram.data.features import FrameStore
from dmlram.data.windows import WindowStore, read_window_index
from dmlram.models.crossfit import crossfit, read_preds, write_preds
from dmlram.models.fusion import STRATEGIES
from dmlram.models.parallel import available_cpus, fork_map
from dmlram.models.training import log_curves


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d, r = args.dataset, params.state.regressor
    torch.set_num_threads(1)  # small models: one thread is as fast and bitwise reproducible
    # the rows' episode/split/fold in memory; frame rows, states, targets and embeddings streamed
    index = read_window_index(layout.windows_dir(d))
    buffer = params.image.buffer_parts
    strategies = [s for s in params.fusion.compare if s != "late"]
    needs_state = any("state_pred" in STRATEGIES[s].needs for s in strategies)
    state_pred = read_preds(layout.preds_path(d, layout.state_model(r)), index)[0] if needs_state else None

    def fit_strategy(job: tuple[str, str]) -> tuple[str, float]:
        b, strategy = job
        start = time.perf_counter()
        store = WindowStore(layout.windows_dir(d), ["frame_rows", "state", "target"], cache_parts=2 * buffer)
        frames = FrameStore(layout.features_dir(d, b), store, cache_parts=2 * buffer)
        cls = STRATEGIES[strategy]
        image_pred = read_preds(layout.preds_path(d, layout.image_model(b)), index)[0] if "image_pred" in cls.needs else None
        model = cls.build({"image_pred": image_pred, "state_pred": state_pred, "frames": frames, "windows": store},
                          params.fusion, buffer)
        name = layout.strategy_model(strategy, b, r)
        result = crossfit(index, model.fit, model.predict, seed=params.seed, label=f"{d}/{name}")
        info = {"model": name, "strategy": strategy, "dataset": d, "inputs": cls.inputs(b, r), "features": frames.info,
                "fusion": params.fusion.model_dump(), "refit": result.final.summary()}
        folder = root / layout.strategies_dir(d, b).name
        write_preds(folder / f"{strategy}.parquet", index, result, info)
        result.final.model.save(folder / f"{strategy}.pt", info)
        log_curves(layout.strategy_curves_dir(d, b) / strategy, result.final, f"{d}/{name}")
        return name, round(time.perf_counter() - start, 3)

    # with fusion.compare: [late] there is nothing to fit, but DVC still expects both outputs
    layout.strategy_curves_root(d).mkdir(parents=True, exist_ok=True)
    with atomic_path(layout.strategies_root(d), is_dir=True) as root:
        for b in params.image.compare:
            (root / layout.strategies_dir(d, b).name).mkdir()
        jobs = [(b, strategy) for b in params.image.compare for strategy in strategies]
        seconds = dict(fork_map(fit_strategy, jobs))
    timing.record(models=len(seconds), model_s=seconds, workers=min(len(jobs), available_cpus()))


if __name__ == "__main__":
    main()
