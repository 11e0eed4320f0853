"""rollout@D: closed-loop rollouts of the headline and baseline policies from the initial
conditions of D's test episodes and from `rollout.fresh_conditions` fresh ones:
metrics/rollouts/<D>.json and plots/<D>/rollouts.png (for a non-sim dataset both say that
rollouts are not available)."""

import torch

from dmlram.analysis.rollout.closed_loop import rollout_dataset, write_rollouts, write_unavailable
from dmlram.core import layout, timing
from dmlram.core.cli import stage_main, stage_setup
from dmlram.models.parallel import available_cpus


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d = args.dataset
    # One thread here as in the forked workers that run the chunks of episodes (fork_map): a
    # closed loop amplifies the last bits of an embedding (two threads instead of one flipped the
    # outcome of two sim_kuka test episodes), so every chunk must embed alike wherever it runs.
    torch.set_num_threads(1)
    cfg = params.dataset(d)
    out_json, out_png = layout.rollouts_path(d), layout.rollouts_plot_path(d)
    if cfg.source != "sim":
        write_unavailable(d, cfg.source, out_json, out_png)
        return
    result, film, seconds = rollout_dataset(d, cfg, raw_dir=layout.raw_dir(d), windows_dir=layout.windows_dir(d),
                                            headline_dir=layout.headline_dir(d), fresh=params.rollout.fresh_conditions)
    write_rollouts(d, result, film, out_json, out_png)
    sets = {key: result[d][key]["scripted"]["episodes"] for key in result[d]["sets"]}
    # rollout_s: per set, seconds summed over its chunks (which ran on up to `cores` workers at once)
    timing.record(episodes=sets, rollout_s=seconds, cores=available_cpus())


if __name__ == "__main__":
    main()
