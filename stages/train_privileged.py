"""train_privileged@D: the privileged control (dmlram.models.privileged): its head (the scene's
privileged.regressor, else the headline's state.regressor) on the state window plus the scene's
task features, `seeds` times, each replicate fitted on the train episodes and predicting every
row (nothing stacks on it: no cross-fit); replicate 0 is saved for the closed loop. A recorded (non-sim) dataset gets only a
line saying why there is none."""

from dmlram.core import layout
from dmlram.core.atomic import atomic_path
from dmlram.core.cli import stage_main, stage_setup
from dmlram.data.preds import write_preds
from dmlram.data.windows import WindowStore, read_window_index
from dmlram.models.crossfit import refit_replicate
from dmlram.models.privileged import TASK_NAMES, PrivilegedModel, controller_params, task_rows
from dmlram.models.state import STATE_COLUMNS, cache_parts, save_estimator


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d = args.dataset
    cfg = params.dataset(d)
    r = params.controller(cfg)
    with atomic_path(layout.privileged_dir(d), is_dir=True) as out:
        if cfg.source != "sim":
            layout.write_not_run(out, f"{d} is recorded ({cfg.source}) data: no scene knows its objects, so it has no "
                                      "privileged control")
            return
        index = read_window_index(layout.windows_dir(d))
        task = task_rows(layout.raw_dir(d), index.episode)
        model = PrivilegedModel(r, WindowStore(layout.windows_dir(d), STATE_COLUMNS, cache_parts(r, params.state)),
                                params, task)
        results = [refit_replicate(index, model, seed=params.seed, replicate=k, label=f"{d}/{layout.PRIVILEGED}")
                   for k in range(params.seeds)]
        info = {"model": layout.PRIVILEGED, "dataset": d, "regressor": r, "params": controller_params(r, params).model_dump(),
                "task_features": list(TASK_NAMES), "privileged": True}
        save_estimator(results[0].final, out / f"{layout.PRIVILEGED}{layout.ESTIMATOR_SUFFIX}")
        write_preds(out / f"{layout.PRIVILEGED}.parquet", index,
                    [type(res)(res.preds, res.produced_by, None, {}) for res in results], info)


if __name__ == "__main__":
    main()
