"""rollout@D: closed-loop rollouts of the headline and baseline policies from the initial
conditions of D's test episodes: metrics/rollouts/<D>.json and plots/<D>/rollouts.png
(for a non-sim dataset both say that rollouts are not available)."""

from dmlram.analysis.rollout.closed_loop import rollout_dataset, write_rollouts, write_unavailable
from dmlram.core import layout, timing
from dmlram.core.cli import stage_main, stage_setup


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d = args.dataset
    cfg = params.dataset(d)
    out_json, out_png = layout.rollouts_path(d), layout.rollouts_plot_path(d)
    if cfg.source != "sim":
        write_unavailable(d, cfg.source, out_json, out_png)
        return
    result, film, seconds = rollout_dataset(d, cfg, raw_dir=layout.raw_dir(d), windows_dir=layout.windows_dir(d),
                                            headline_dir=layout.headline_dir(d))
    write_rollouts(d, result, film, out_json, out_png)
    timing.record(episodes=next(iter(result[d].values()))["episodes"], rollout_s=seconds)


if __name__ == "__main__":
    main()
