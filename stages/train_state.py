"""train_state@D-R: regressor R on the state window, out-of-fold on train, refit for val/test."""

import pickle
from pathlib import Path

from dmlram.atomic import atomic_path
from dmlram.crossfit import crossfit, write_preds
from dmlram.cli import stage_main, stage_setup
from dmlram.state_models import StateModel
from dmlram.windows import read_windows


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset", "regressor")
    d, r = args.dataset, args.regressor
    windows = read_windows(Path("data/windows") / d)
    model = StateModel(r, windows, params.state)
    preds, produced_by, final = crossfit(windows, model.fit, model.predict, params.seed, f"{d}/state-{r}")
    info = {"model": f"state-{r}", "dataset": d, "params": getattr(params.state, r).model_dump()}
    write_preds(Path("data/preds") / d / f"state-{r}.parquet", windows, preds, produced_by, info)
    with atomic_path(Path("data/models") / d / f"state-{r}.pkl") as tmp:
        tmp.write_bytes(pickle.dumps(final))


if __name__ == "__main__":
    main()
