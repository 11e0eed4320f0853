"""train_state@D-R: regressor R on the state window, out-of-fold on train, refit for val/test."""

import argparse
import pickle
from pathlib import Path

from dmlram.atomic import atomic_path
from dmlram.crossfit import crossfit, write_preds
from dmlram.errors import stage_main
from dmlram.params import load_params
from dmlram.state_models import StateModel
from dmlram.windows import read_windows


@stage_main
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("dataset")
    parser.add_argument("regressor")
    args = parser.parse_args()
    params = load_params()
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
