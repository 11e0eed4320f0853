"""dagger@D: DAgger rounds of the privileged control (dmlram.analysis.rollout.dagger): from
train_privileged's replicate 0, `dagger.rounds` times roll it out from `dagger.conditions` initial
conditions of the round's own, label every state it met with the corrective expert and refit its
head on the demonstrations' train rows and every label so far. Writes the last model and the
rounds' record, which rollout_baselines@D rolls out beside the privileged control; or only a line
saying why there are no rounds (dagger.rounds 0, recorded data, the sgd head)."""

from dmlram.analysis.rollout.closed_loop import EPISODES_TOGETHER
from dmlram.analysis.rollout.dagger import DAGGER_OFFSET, dagger_rounds, privileged_learner
from dmlram.core import layout, timing
from dmlram.core.atomic import atomic_path, write_json
from dmlram.core.cli import stage_main, stage_setup
from dmlram.models.state import save_estimator

NOTE = ("successes: of the mixture each round rolled out (the model fitted before that round, each step played by "
        "the expert instead with probability expert_share), on that round's own conditions")


def why_not(cfg, params) -> str | None:
    if params.dagger.rounds == 0:
        return "dagger.rounds is 0; `dvc exp run -S dagger.rounds=3` runs three"
    if cfg.source != "sim":
        return f"recorded ({cfg.source}) data: no scene to roll out in, no expert to label"
    if params.controller(cfg) == "sgd":
        return "the privileged control's head is sgd (streamed, one regressor per action): the rounds refit rf or mlp only"
    return None


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d, cfg, hp = args.dataset, params.dataset(args.dataset), params.dagger
    with atomic_path(layout.dagger_dir(d), is_dir=True) as out:
        reason = why_not(cfg, params)
        if reason:
            layout.write_not_run(out, reason)
            return
        learner = privileged_learner(d, params)
        rounds = dagger_rounds(cfg, learner, rounds=hp.rounds, conditions=hp.conditions, beta=hp.beta,
                               chunk=EPISODES_TOGETHER)
        save_estimator(learner.model, out / f"{layout.PRIVILEGED_DAGGER}{layout.ESTIMATOR_SUFFIX}")
        write_json(out / layout.DAGGER_FILE, {
            "model": layout.PRIVILEGED_DAGGER, "dataset": d, "from": layout.PRIVILEGED, "head": params.controller(cfg),
            "privileged": True,
            "demonstration_rows": learner.demonstration_rows, "conditions_from_sim_index": DAGGER_OFFSET,
            "rounds": rounds, "note": NOTE})
    timing.record(rounds=hp.rounds, conditions=hp.conditions, beta=hp.beta)


if __name__ == "__main__":
    main()
