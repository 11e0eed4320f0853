"""dagger@D: DAgger rounds of the privileged control (dmlram.analysis.rollout.dagger): from
train_privileged's replicate 0, `dagger.rounds` times roll it out from `dagger.conditions` initial
conditions of the round's own, label every state it met with the corrective expert and refit the
forest on the demonstrations' train rows and every label so far. Writes the last model and the
rounds' record, which rollout_baselines@D rolls out beside the privileged control; or only a line
saying why there are no rounds (dagger.rounds 0, recorded data, a regressor other than the forest)."""

import numpy as np

from dmlram.analysis.rollout.closed_loop import EPISODES_TOGETHER
from dmlram.analysis.rollout.dagger import DAGGER_OFFSET, dagger_rounds
from dmlram.analysis.rollout.policies import PrivilegedPolicy
from dmlram.core import layout, timing
from dmlram.core.atomic import atomic_path, write_json
from dmlram.core.cli import stage_main, stage_setup
from dmlram.data.windows import WindowStore, read_norm, read_window_index
from dmlram.deploy.policy import HeadlinePolicy
from dmlram.models.privileged import PrivilegedModel, task_rows
from dmlram.models.state import STATE_COLUMNS, cache_parts, load_estimator, make_regressor, save_estimator


def why_not(cfg, params) -> str | None:
    if params.dagger.rounds == 0:
        return "dagger.rounds is 0; `dvc exp run -S dagger.rounds=3` runs three"
    if cfg.source != "sim":
        return f"recorded ({cfg.source}) data: no scene to roll out in, no expert to label"
    if params.state.regressor != "rf":
        return f"state.regressor is {params.state.regressor}: the rounds refit the forest (rf) only"
    return None


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d, cfg, hp = args.dataset, params.dataset(args.dataset), params.dagger
    with atomic_path(layout.dagger_dir(d), is_dir=True) as out:
        reason = why_not(cfg, params)
        if reason:
            write_json(out / layout.NOT_RUN_FILE, {"reason": reason})
            return
        index = read_window_index(layout.windows_dir(d))
        store = WindowStore(layout.windows_dir(d), STATE_COLUMNS, cache_parts("rf", params.state))
        demos = PrivilegedModel("rf", store, params.state, task_rows(layout.raw_dir(d), index.episode))
        x, y = demos.xy(demos.rows_for_fit(np.flatnonzero(index.mask("train")), params.seed))
        first = load_estimator(layout.model_path(d, layout.PRIVILEGED))  # train_privileged's replicate 0

        def make_policy(model):
            return PrivilegedPolicy(HeadlinePolicy.from_pretrained(layout.headline_dir(d), "state_only"), model)

        def fit(xs, ys):
            return make_regressor("rf", params.state, params.seed).fit(xs, ys)

        model, rounds = dagger_rounds(cfg, make_policy, fit, x, y, first, rounds=hp.rounds, conditions=hp.conditions,
                                      beta=hp.beta, norm=read_norm(layout.windows_dir(d)), chunk=EPISODES_TOGETHER)
        save_estimator(model, out / f"{layout.PRIVILEGED_DAGGER}{layout.ESTIMATOR_SUFFIX}")
        write_json(out / layout.DAGGER_FILE, {
            "model": layout.PRIVILEGED_DAGGER, "dataset": d, "from": layout.PRIVILEGED, "privileged": True,
            "demonstration_rows": int(len(x)), "conditions_from_sim_index": DAGGER_OFFSET, "rounds": rounds,
            "note": ("successes: of the mixture that round rolled out (the last model's actions, each step the "
                     "expert's with probability expert_share), on that round's own conditions")})
    timing.record(rounds=hp.rounds, conditions=hp.conditions, beta=hp.beta)


if __name__ == "__main__":
    main()
