"""train_state@D-R: regressor R on the state window, out-of-fold on train, refit for val/test."""

import pickle

from dmlram import layout
from dmlram.atomic import atomic_path
from dmlram.cli import stage_main, stage_setup
from dmlram.crossfit import crossfit, write_preds
from dmlram.state_models import STATE_COLUMNS, StateModel, cache_parts
from dmlram.windows import WindowStore, read_window_index


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset", "regressor")
    d, r = args.dataset, args.regressor
    name = layout.state_model(r)
    # the rows' episode/split/fold in memory; their states and targets streamed from the parts
    windows = read_window_index(layout.windows_dir(d))
    store = WindowStore(layout.windows_dir(d), STATE_COLUMNS, cache_parts(r, params.state))
    model = StateModel(r, store, params.state)
    result = crossfit(windows, model.fit, model.predict, seed=params.seed, label=f"{d}/{name}")
    info = {"model": name, "dataset": d, "params": getattr(params.state, r).model_dump(), "fit_rows": model.fit_rows}
    write_preds(layout.preds_path(d, name), windows, result, info)
    with atomic_path(layout.model_path(d, name)) as tmp:
        tmp.write_bytes(pickle.dumps(result.final))


if __name__ == "__main__":
    main()
