"""fuse@D: the late-fusion CNN over image-B and state-R predictions, for every compared pair (B, R),
`seeds` times: replicate r is fitted on replicate r of both models' predictions.

Batched: every (pair, fold or refit) of a replicate is a member of one batched model
(`dmlram.models.fusion.fit_fusions_batched`, `dmlram.models.ensemble`), each with its own seed,
rows, epoch order and early stopping, so a member is what it would be alone; the replicates run
in forked workers, one per core, on one thread each (a fixed grouping: the files do not depend
on the number of cores).
"""

import torch

from dmlram.core import layout, timing
from dmlram.core.arrow import from_fixed_list
from dmlram.core.atomic import atomic_path
from dmlram.core.cli import stage_main, stage_setup
from dmlram.core.parallel import available_cpus, parallel_map
from dmlram.core.params import replicate_seed
from dmlram.data.preds import read_preds, write_preds
from dmlram.data.windows import read_window_columns, read_window_index
from dmlram.models.crossfit import assemble, crossfit_plan, lean
from dmlram.models.fusion import FusionModel, fit_fusions_batched
from dmlram.models.training import log_curves


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d = args.dataset
    # The model is tiny: one thread is as fast, and two made runs differ in the last bits, which
    # early stopping then amplified (up to 0.01 in test MSE between identical runs).
    torch.set_num_threads(1)
    # late fusion reads predictions only: it holds them, the rows' targets and their index (a WindowIndex)
    index = read_window_index(layout.windows_dir(d))
    target = from_fixed_list(read_window_columns(layout.windows_dir(d), ["target"])["target"])
    image = {b: read_preds(layout.preds_path(d, layout.image_model(b)), index, replicates=params.seeds)
             for b in params.image.compare}
    state = {r: read_preds(layout.preds_path(d, layout.state_model(r)), index, replicates=params.seeds)[0]
             for r in params.state.compare}

    def info(b: str, r: str, refit) -> dict:
        return {"model": layout.fusion_model(b, r), "dataset": d, "inputs": [layout.image_model(b), layout.state_model(r)],
                "trained_on": "out-of-fold predictions of the train episodes", "features": image[b][1]["features"],
                "fusion": params.fusion.model_dump(), "refit": refit}

    pairs = [(b, r) for b in image for r in state]

    def fit_replicate(replicate: int):
        """Every pair's cross-fit for one replicate, as one batched fit: {pair: result}, seconds."""
        import time

        start = time.perf_counter()
        plan = crossfit_plan(index, replicate_seed(params.seed, replicate))
        models = {(b, r): FusionModel(image[b][0][replicate], state[r][replicate], target, params.fusion) for b, r in pairs}
        done = fit_fusions_batched([(models[pair], f) for pair in pairs for f in plan], params.fusion)
        results = {pair: assemble(index, plan, [p for _, p in done[i * len(plan):(i + 1) * len(plan)]],
                                  [f for f, _ in done[i * len(plan):(i + 1) * len(plan)]],
                                  label=f"{d}/{layout.fusion_model(*pair)} replicate {replicate}")
                   for i, pair in enumerate(pairs)}
        return results, round(time.perf_counter() - start, 3)

    with atomic_path(layout.fusion_dir(d), is_dir=True) as out:  # all pairs appear together or not at all
        replicates = parallel_map(fit_replicate, list(range(params.seeds)))
        for b, r in pairs:
            name = layout.fusion_model(b, r)
            final = replicates[0][0][(b, r)].final
            final.model.save(out / layout.model_path(d, name).name, info(b, r, final.summary()))
            log_curves(layout.curves_dir(d, name), final, f"{d}/{name}")
            mine = [lean(results[(b, r)]) for results, _ in replicates]
            pair_info = {**info(b, r, mine[0].final), "refit_replicates": [x.final for x in mine]}
            write_preds(out / layout.preds_path(d, name).name, index, mine, pair_info)
    timing.record(pairs=len(pairs), replicates=params.seeds, replicate_s=[s for _, s in replicates],
                  members_per_replicate=len(pairs) * len(crossfit_plan(index, params.seed)),
                  workers=min(params.seeds, available_cpus()))


if __name__ == "__main__":
    main()
