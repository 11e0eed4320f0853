"""fuse_strategies@D: the other fusion strategies of `fusion.compare` (early, hybrid, the
stacking control, the language ones) for the headline pair (`image.backbone` and
`state.regressor`), beside its late fusion of fuse@D, `seeds` times: replicate r reads replicate
r of the image and state predictions. A language strategy S is fitted twice: on the instructions'
embeddings by `language.encoder` (S) and by its random-weight twin (S_random); where the dataset's
instructions tell nothing apart (data/language/<D>/not_run.json) it is skipped, and the tables say why.

Only the headline backbone's: the strategy table compares them for the headline pair, and the
other backbones' (four fifths of this stage's time) were fitted and never reported. The
(strategy, replicate) fits run in forked workers, one per core (`fit_replicates`); each is
trained exactly as alone (its own seeded fits, one thread).
"""

import torch

from dmlram.core import layout, timing
from dmlram.core.arrow import from_fixed_list
from dmlram.core.atomic import atomic_path
from dmlram.core.cli import stage_main, stage_setup
from dmlram.core.parallel import available_cpus
from dmlram.data.features import FrameStore
from dmlram.data.language import Instructions, not_run_reason
from dmlram.data.preds import read_preds, write_preds
from dmlram.data.windows import WindowStore, read_window_columns, read_window_index
from dmlram.models.crossfit import crossfit_replicate, fit_replicates
from dmlram.models.fusion import STRATEGIES
from dmlram.models.training import log_curves


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d, b, r = args.dataset, params.image.backbone, params.state.regressor
    torch.set_num_threads(1)  # small models: one thread is as fast and bitwise reproducible
    # the rows' episode/split/fold in memory; frame rows, states, targets and embeddings streamed
    index = read_window_index(layout.windows_dir(d))
    buffer = params.image.buffer_parts
    language_dir = layout.language_dir(d)
    skipped = not_run_reason(language_dir)
    fits = layout.strategy_fits(params.fusion.compare, params.language.encoder, language=skipped is None)
    strategy_of = {name: (s, e) for name, s, e in fits}
    needs = {n for _, s, _ in fits for n in STRATEGIES[s].needs}
    state_pred = (read_preds(layout.preds_path(d, layout.state_model(r)), index, replicates=params.seeds)[0]
                  if "state_pred" in needs else None)
    image_pred = (read_preds(layout.preds_path(d, layout.image_model(b)), index, replicates=params.seeds)[0]
                  if "image_pred" in needs else None)
    target = from_fixed_list(read_window_columns(layout.windows_dir(d), ["target"])["target"]) if "target" in needs else None

    def stores(replicate: int):  # a random twin's replicate r reads its initialisation r
        store = WindowStore(layout.windows_dir(d), ["frame_rows", "state", "target"], cache_parts=2 * buffer)
        return store, FrameStore(layout.features_dir(d, b, replicate), store, cache_parts=2 * buffer)

    instructions = {}
    if "instruction" in needs:  # each window's instruction id, for each encoder's embeddings
        frame_rows = from_fixed_list(read_window_columns(layout.windows_dir(d), ["frame_rows"])["frame_rows"])
        instructions = {e: Instructions(language_dir, e) for _, _, e in fits if e}
        instructions = {e: (x.for_windows(frame_rows), x.info) for e, x in instructions.items()}

    def info(name: str, frames, refit) -> dict:
        strategy, encoder = strategy_of[name]
        return {"model": layout.strategy_model(name, b, r), "strategy": strategy, "dataset": d,
                "inputs": STRATEGIES[strategy].inputs(b, r), "features": frames.info,
                **({"text_encoder": instructions[encoder][1]} if encoder else {}),
                "fusion": params.fusion.model_dump(), "refit": refit}

    def fit_strategy(name: str, replicate: int):
        strategy, encoder = strategy_of[name]
        store, frames = stores(replicate)
        available = {"image_pred": None if image_pred is None else image_pred[replicate],
                     "state_pred": None if state_pred is None else state_pred[replicate],
                     "frames": frames, "windows": store, "target": target,
                     "instruction": instructions[encoder][0] if encoder else None}
        model_id = layout.strategy_model(name, b, r)

        def keep(final) -> None:
            final.model.save(folder / layout.strategy_file(name, layout.NETWORK_SUFFIX), info(name, frames, final.summary()))
            log_curves(layout.strategy_curves_dir(d, b) / name, final, f"{d}/{model_id}")

        model = STRATEGIES[strategy].build(available, params.fusion, buffer)
        return crossfit_replicate(index, model, seed=params.seed, replicate=replicate, label=f"{d}/{model_id}", keep=keep)

    # with fusion.compare: [late] there is nothing to fit, but DVC still expects both outputs
    layout.strategy_curves_root(d).mkdir(parents=True, exist_ok=True)
    with atomic_path(layout.strategies_root(d), is_dir=True) as root:
        folder = root / layout.strategies_dir(d, b).name
        folder.mkdir()
        results, seconds = fit_replicates(list(strategy_of), params.seeds, fit_strategy)
        frames = stores(0)[1]  # for its info only
        for strategy, replicates in results.items():
            model_info = {**info(strategy, frames, replicates[0].final),
                          "refit_replicates": [x.final for x in replicates]}
            write_preds(folder / layout.strategy_file(strategy), index, replicates, model_info)
    timing.record(models=len(seconds), replicates=params.seeds,
                  model_s={layout.strategy_model(s, b, r): v for s, v in seconds.items()},
                  workers=min(len(fits) * params.seeds, available_cpus()), language_skipped=skipped)


if __name__ == "__main__":
    main()
