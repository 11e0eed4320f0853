"""fuse@D: the late-fusion CNN over image-B and state-R predictions, for every compared pair (B, R),
`seeds` times: replicate r is fitted on replicate r of both models' predictions.

One process fits every pair: each fit takes about a second and a half here, less than a process
importing torch (one fuse stage per pair spent ~5 s of its ~6 s before its first epoch); the
(pair, replicate) fits run in forked workers, one per core (`fit_replicates`). A fit is trained
exactly as alone (same seed, one thread), so its files do not depend on the others.
"""

import torch

from dmlram.core import layout, timing
from dmlram.core.arrow import from_fixed_list
from dmlram.core.atomic import atomic_path
from dmlram.core.cli import stage_main, stage_setup
from dmlram.core.parallel import available_cpus
from dmlram.data.preds import read_preds, write_preds
from dmlram.data.windows import read_window_columns, read_window_index
from dmlram.models.crossfit import crossfit_replicate, fit_replicates
from dmlram.models.fusion import FusionModel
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

    def fit_pair(pair: tuple[str, str], replicate: int):
        b, r = pair
        name = layout.fusion_model(b, r)

        def keep(final) -> None:
            final.model.save(out / layout.model_path(d, name).name, info(b, r, final.summary()))
            log_curves(layout.curves_dir(d, name), final, f"{d}/{name}")

        model = FusionModel(image[b][0][replicate], state[r][replicate], target, params.fusion)
        return crossfit_replicate(index, model, seed=params.seed, replicate=replicate, label=f"{d}/{name}", keep=keep)

    pairs = [(b, r) for b in image for r in state]
    with atomic_path(layout.fusion_dir(d), is_dir=True) as out:  # all pairs appear together or not at all
        results, seconds = fit_replicates(pairs, params.seeds, fit_pair)
        for (b, r), replicates in results.items():
            pair_info = {**info(b, r, replicates[0].final), "refit_replicates": [x.final for x in replicates]}
            write_preds(out / layout.preds_path(d, layout.fusion_model(b, r)).name, index, replicates, pair_info)
    timing.record(pairs=len(pairs), replicates=params.seeds, pair_s={layout.pair(*p): s for p, s in seconds.items()},
                  workers=min(len(pairs) * params.seeds, available_cpus()))



if __name__ == "__main__":
    main()
