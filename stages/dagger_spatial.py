"""dagger_spatial@D: DAgger rounds of the spatial variant (dmlram.analysis.rollout.dagger), as
dagger@D runs them for the privileged control: from train_spatial's replicate 0 (of the language
twin where the instructions vary, else of the spatial model), `dagger.rounds` times roll it out
from `dagger.conditions` initial conditions of the round's own, record each visited frame's maps
and state window, label each state with the corrective expert, and refit on the train episodes
and every visited episode so far (early stopping on the val episodes, replicate 0's seed). Writes
the last network (<model>_dagger.safetensors, which rollout@D rolls out beside the model it
started from) and the rounds' record; or only a line saying why there are no rounds."""

from dmlram.core import layout, timing
from dmlram.core.atomic import atomic_path, write_json
from dmlram.core.cli import stage_main, stage_setup
from dmlram.data.language import not_run_reason

NOTE = ("successes: of the mixture each round rolled out (the network fitted before that round, each step played "
        "by the expert instead with probability expert_share), on that round's own conditions")


def why_not(cfg, params, d: str) -> str | None:
    if not params.dagger.spatial:
        return "dagger.spatial is false; `dvc exp run -S dagger.spatial=true` runs the spatial variant's rounds"
    if params.dagger.rounds == 0:
        return "dagger.rounds is 0; `dvc exp run -S dagger.rounds=3` runs three"
    if cfg.source != "sim":
        return f"recorded ({cfg.source}) data: no scene to roll out in, no expert to label"
    return not_run_reason(layout.spatial_dir(d))  # train_spatial's own reason, if it fitted nothing


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d, cfg, hp = args.dataset, params.dataset(args.dataset), params.dagger
    with atomic_path(layout.spatial_dagger_dir(d), is_dir=True) as out:
        reason = why_not(cfg, params, d)
        if reason:
            layout.write_not_run(out, reason)
            return
        # imported here: switched off (the default), the stage costs its check, not torch's import
        import torch

        from dmlram.analysis.rollout.closed_loop import EPISODES_TOGETHER
        from dmlram.analysis.rollout.dagger import DAGGER_OFFSET, dagger_rounds, spatial_learner

        torch.set_num_threads(1)  # as train_spatial and the rollouts: every map and fit on one thread, wherever it runs
        learner = spatial_learner(d, params)
        rounds = dagger_rounds(cfg, learner, rounds=hp.rounds, conditions=hp.conditions, beta=hp.beta,
                               chunk=EPISODES_TOGETHER)
        start, name = learner.start, learner.start + layout.DAGGER_SUFFIX
        learner.net.save(out / layout.model_path(d, name).name, {
            **{k: learner.info[k] for k in ("dataset", "spatial", "maps", "text_encoder") if k in learner.info},
            "model": name, "from": start, "refit": learner.fitted.summary(),
            "trained_on": "the train episodes and every episode the DAgger rounds visited (the expert's labels)"})
        write_json(out / layout.DAGGER_FILE, {
            "model": name, "dataset": d, "from": start, "demonstration_rows": learner.demonstration_rows,
            "conditions_from_sim_index": DAGGER_OFFSET, "rounds": rounds, "note": NOTE})
    timing.record(rounds=hp.rounds, conditions=hp.conditions, beta=hp.beta)


if __name__ == "__main__":
    main()
