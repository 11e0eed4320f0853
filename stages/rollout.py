"""rollout@D: closed-loop rollouts of the headline and its image model alone (and the end-to-end
baseline where end_to_end.enabled, and the headline with language where the language models were
fitted, with its blind control, the spatial variant and, where the instructions vary, its language
twin with its blind control, and the end-to-end baseline with language where both, and the
spatial variant after dagger_spatial@D's rounds where they ran: each episode's instruction given
before its first step) from the same
initial conditions as rollout_baselines@D, paired with the baselines' results (McNemar):
metrics/rollouts/<D>.json and plots/<D>/rollouts.png (for a non-sim dataset both say that
rollouts are not available)."""

import json

import torch

from dmlram.analysis.rollout.closed_loop import (
    BLIND,
    END_TO_END,
    END_TO_END_LANGUAGE,
    LEARNED,
    SPATIAL,
    SPATIAL_BLIND,
    SPATIAL_DAGGER,
    SPATIAL_DAGGER_BLIND,
    SPATIAL_LANGUAGE,
    SPATIAL_LANGUAGE_DAGGER,
    WITH_LANGUAGE,
    initial_conditions,
    run_sets,
    same_conditions,
    summarize_sets,
    write_rollouts,
    write_unavailable,
)
from dmlram.analysis.rollout.dagger import spatial_start
from dmlram.analysis.rollout.policies import load_policies
from dmlram.core import layout, timing
from dmlram.core.cli import stage_main, stage_setup
from dmlram.core.errors import ContractError
from dmlram.core.parallel import available_cpus
from dmlram.data.language import not_run_reason


@stage_main
def main() -> None:
    args, params = stage_setup(__doc__, "dataset")
    d = args.dataset
    # One thread here as in the workers that run the chunks of episodes (parallel_map): a closed
    # loop amplifies the last bits of an embedding (two threads instead of one flipped the
    # outcome of two sim_kuka test episodes), so every chunk must embed alike wherever it runs.
    torch.set_num_threads(1)
    cfg = params.dataset(d)
    out_json, out_png = layout.rollouts_path(d), layout.rollouts_plot_path(d)
    if cfg.source != "sim":
        write_unavailable(d, cfg.source, out_json, out_png)
        return
    path = layout.baseline_rollouts_path(d)
    if not path.is_file():
        raise ContractError(f"{path}: not found; run `dvc repro` (rollout_baselines writes it)")
    baselines = json.loads(path.read_text())
    conditions = initial_conditions(cfg, layout.raw_dir(d), layout.windows_dir(d), params.rollout.fresh_conditions)
    # the headline with language where it was fitted (late_language compared, instructions that vary)
    varies = not_run_reason(layout.language_dir(d)) is None  # the instructions tell episodes apart
    e2e = params.end_to_end.enabled
    language = varies and "late_language" in params.fusion.compare
    names = (LEARNED + (SPATIAL,) + ((END_TO_END,) if e2e else ()) + ((WITH_LANGUAGE, BLIND) if language else ())
             + ((SPATIAL_LANGUAGE, SPATIAL_BLIND) if varies else ()) + ((END_TO_END_LANGUAGE,) if e2e and varies else ()))
    if not_run_reason(layout.spatial_dagger_dir(d)) is None:  # the DAgger rounds of the spatial variant ran
        dagger = spatial_start(d) + layout.DAGGER_SUFFIX
        names += (dagger, SPATIAL_DAGGER_BLIND) if dagger == SPATIAL_LANGUAGE_DAGGER else (dagger,)
    b = params.image.backbone
    policies = load_policies(layout.headline_dir(d), names,
                             {n: layout.model_path(d, n) for n in (END_TO_END, END_TO_END_LANGUAGE)},
                             layout.strategies_dir(d, b) / layout.strategy_file("late_language", layout.NETWORK_SUFFIX),
                             layout.language_dir(d), scene=cfg.scene,  # the instructions' embeddings looked up: no text encoder loaded
                             spatial_models={n: layout.model_path(d, n) for n in (SPATIAL, SPATIAL_LANGUAGE, SPATIAL_DAGGER,
                                                                                     SPATIAL_LANGUAGE_DAGGER)})
    rows, film, seconds = run_sets(cfg, conditions, policies)
    same_conditions(baselines, rows)
    # every set the baselines ran (the swapped one may hold only theirs), with this stage's policies beside them
    result = summarize_sets(d, cfg, {key: {**baselines[key], **rows.get(key, {})} for key in conditions if key in baselines})
    write_rollouts(d, result, film, out_json, out_png)
    # rollout_s: per set, seconds summed over its chunks (which ran on up to `cores` workers at once)
    timing.record(episodes={key: len(c) for key, c in conditions.items()}, rollout_s=seconds, cores=available_cpus())


if __name__ == "__main__":
    main()
