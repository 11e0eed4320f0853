"""rollout@D: closed-loop rollouts of the headline and baseline policies from the initial
conditions of D's test episodes: metrics/rollouts/<D>.json and plots/<D>/rollouts.png
(for a non-sim dataset both say that rollouts are not available)."""

from dmlram import layout, timing
from dmlram.cli import stage_main, stage_setup
from dmlram.rollout import rollout_dataset, write_rollouts, write_unavailable


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d = args.dataset
    cfg = params.dataset(d)
    if cfg.source != "sim":
        write_unavailable(d, cfg.source)
        return
    result, film, seconds = rollout_dataset(d, cfg, layout.headline_dir(d))
    write_rollouts(d, result, film)
    timing.record(episodes=next(iter(result[d].values()))["episodes"], rollout_s=seconds)


if __name__ == "__main__":
    main()
