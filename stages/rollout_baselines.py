"""rollout_baselines@D: closed-loop rollouts of the policies that do not read the headline's image
backbone (the scripted one, on bridge also the scripted one taking the nearer object, the
corrective expert that labels DAgger's states, the mean action, the state model alone, the
privileged control and, after dagger@D's rounds, its DAgger refit, and where perceive@D taught
perception the privileged control acting on what it perceives, with its blind control where the
instructions vary) from the initial conditions of D's test episodes and from
`rollout.fresh_conditions` fresh ones: per-episode results in data/rollouts/<D>/baselines.json,
which rollout@D pairs with the headline's (for a non-sim dataset the file says that rollouts are
not available). The perceived policies' worlds are rendered from the camera their perception
reads; the worlds are the same whichever camera (dmlram.core.cameras)."""

from dmlram.analysis.rollout.closed_loop import (
    BASELINES,
    DAGGER,
    NEARER,
    PERCEIVED,
    PERCEIVED_BLIND,
    initial_conditions,
    run_sets,
    summarize_sets,
)
from dmlram.analysis.rollout.policies import load_policies
from dmlram.core import layout, timing
from dmlram.core.atomic import write_json
from dmlram.core.cli import stage_main, stage_setup
from dmlram.core.parallel import available_cpus
from dmlram.data.language import not_run_reason


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d = args.dataset
    cfg = params.dataset(d)
    out = layout.baseline_rollouts_path(d)
    if cfg.source != "sim":
        write_json(out, {"available": False, "source": cfg.source})
        return
    conditions = initial_conditions(cfg, layout.raw_dir(d), layout.windows_dir(d), params.rollout.fresh_conditions)
    names = BASELINES + ((NEARER,) if cfg.scene == "bridge" else ())  # two objects: which one the layout alone gives
    models = {name: layout.model_path(d, name) for name in (layout.PRIVILEGED, DAGGER)}
    names += (DAGGER,) if models[DAGGER].is_file() else ()  # dagger@D ran its rounds
    policies = load_policies(layout.headline_dir(d), names, privileged_models=models)
    rows, _, seconds = run_sets(cfg, conditions, policies)
    perception = layout.model_path(d, layout.PERCEPTION)
    if perception.is_file():  # perceive@D taught perception: rolled out in worlds its camera renders
        varies = not_run_reason(layout.language_dir(d)) is None  # the instructions tell episodes apart: a blind control
        seen = load_policies(layout.headline_dir(d), (PERCEIVED,) + ((PERCEIVED_BLIND,) if varies else ()),
                             privileged_models=models, perception_path=perception, language_dir=layout.language_dir(d),
                             scene=cfg.scene)
        more, _, more_seconds = run_sets(cfg.model_copy(update={"camera": seen[PERCEIVED].camera}), conditions, seen)
        for key, by_policy in more.items():
            rows[key].update(by_policy)
            seconds[f"{key}_perceived"] = more_seconds[key]
    summarize_sets(d, cfg, rows)  # checks that the scripted policy reproduces fetch's outcomes, before writing
    write_json(out, {"available": True, **rows})
    timing.record(episodes={key: len(c) for key, c in conditions.items()}, rollout_s=seconds, cores=available_cpus())


if __name__ == "__main__":
    main()
