"""train_state@D-R: regressor R on the state window, out-of-fold on train, refit for val/test,
`seeds` times (training replicates; replicate 0's refit is the model saved and exported)."""

from dmlram.core import layout
from dmlram.core.cli import stage_main, stage_setup
from dmlram.data.preds import write_preds
from dmlram.data.windows import WindowStore, read_window_index
from dmlram.models.crossfit import crossfit_replicate
from dmlram.models.state import STATE_COLUMNS, StateModel, cache_parts, save_estimator


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset", "regressor")
    d, r = args.dataset, args.regressor
    name = layout.state_model(r)
    # the rows' episode/split/fold in memory; their states and targets streamed from the parts
    index = read_window_index(layout.windows_dir(d))
    store = WindowStore(layout.windows_dir(d), STATE_COLUMNS, cache_parts(r, params.state))
    model = StateModel(r, store, params.state)
    # in turn, not forked: the forest fits on every core itself (n_jobs=-1); each replicate's
    # fitted models are dropped once it has predicted, but replicate 0's refit (exported)
    kept = {}
    results = [crossfit_replicate(index, model, seed=params.seed, replicate=k, label=f"{d}/{name}",
                                  keep=lambda final: kept.update(final=final))[0] for k in range(params.seeds)]
    info = {"model": name, "dataset": d, "params": getattr(params.state, r).model_dump(), "fit_rows": model.fit_rows}
    write_preds(layout.preds_path(d, name), index, results, info)
    save_estimator(kept["final"], layout.model_path(d, name))


if __name__ == "__main__":
    main()
