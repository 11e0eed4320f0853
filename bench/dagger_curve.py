"""Closed-loop success of the privileged control against the number of DAgger rounds, and what
the rounds would give if the expert drove every step (more clean demonstrations, no learner
states: beta 1), on the fresh conditions the rollouts use.

    cd <a project after `dvc repro`> && PYTHONPATH=src python <this repo>/bench/dagger_curve.py \\
        [--datasets sim_kuka sim_bridge] [--rounds 3] [--betas 0.5 1.0] [--expert-only] [--json PATH]

For each dataset, beta and k = 0..rounds: the model after k rounds (k = 0: train_privileged's
replicate 0; `dagger.conditions` conditions per round, as dagger@D runs them) rolled out from the
`rollout.fresh_conditions` fresh conditions. The model after `dagger.rounds` rounds at
`dagger.beta` is the one rollout_baselines calls privileged_dagger: its count here must be the
one in metrics/rollouts/<D>.json. Each k re-runs the rounds before it (same seeds, same models),
so this takes minutes. First, the corrective expert's own successes from the same conditions
(every step its label; the scripted policy's are in metrics/rollouts/<D>.json). Numbers depend on
the CPU only through time (named in the output).
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from repro import cpu_name  # noqa: E402


def curve(d: str, params, rounds: int, beta: float) -> list[int]:
    from dmlram.analysis.rollout.closed_loop import EPISODES_TOGETHER
    from dmlram.analysis.rollout.conditions import fresh_conditions
    from dmlram.analysis.rollout.dagger import dagger_rounds, visit
    from dmlram.analysis.rollout.policies import PrivilegedPolicy
    from dmlram.core import layout
    from dmlram.data.windows import WindowStore, read_norm, read_window_index
    from dmlram.deploy.policy import HeadlinePolicy
    from dmlram.models.privileged import PrivilegedModel, task_rows
    from dmlram.models.state import STATE_COLUMNS, cache_parts, load_estimator, make_regressor

    cfg = params.dataset(d)
    index = read_window_index(layout.windows_dir(d))
    store = WindowStore(layout.windows_dir(d), STATE_COLUMNS, cache_parts("rf", params.state))
    demos = PrivilegedModel("rf", store, params.state, task_rows(layout.raw_dir(d), index.episode))
    x, y = demos.xy(demos.rows_for_fit(np.flatnonzero(index.mask("train")), params.seed))
    first = load_estimator(layout.model_path(d, layout.PRIVILEGED))
    norm = read_norm(layout.windows_dir(d))
    fresh = fresh_conditions(cfg, params.rollout.fresh_conditions)

    def make_policy(model):
        return PrivilegedPolicy(HeadlinePolicy.from_pretrained(layout.headline_dir(d), "state_only"), model)

    def fit(xs, ys):
        return make_regressor("rf", params.state, params.seed).fit(xs, ys)

    out = []
    for k in range(rounds + 1):
        model = first if k == 0 else dagger_rounds(cfg, make_policy, fit, x, y, first, rounds=k,
                                                   conditions=params.dagger.conditions, beta=beta, norm=norm,
                                                   chunk=EPISODES_TOGETHER)[0]
        out.append(int(sum(visit(cfg, fresh, make_policy(model), EPISODES_TOGETHER)[2])))
        print(f"{d} beta {beta} after {k} rounds: {out[-1]} of {len(fresh)}", flush=True)
    return out


def expert(d: str, params) -> int:
    """Successes of the corrective expert itself (every step its label) from the fresh conditions."""
    from dmlram.analysis.rollout.conditions import fresh_conditions
    from dmlram.sources.lockstep import run_lockstep
    from dmlram.sources.scene import Scene
    from dmlram.sources.tasks import episode_rng

    cfg = params.dataset(d)
    fresh = fresh_conditions(cfg, params.rollout.fresh_conditions)
    scenes = [Scene(cfg.scene, cfg.image_size, cfg.max_steps, cfg.action_noise) for _ in fresh]
    try:
        rollouts = run_lockstep(scenes, [episode_rng(c.seed, c.index) for c in fresh],
                                lambda which, rgbs, states: [np.zeros(7)] * len(which), images=False,
                                label=True, expert_share=1.0)
    finally:
        for scene in scenes:
            scene.close()
    return int(sum(r.success for r in rollouts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", nargs="+", default=["sim_kuka", "sim_bridge"])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--betas", nargs="+", type=float, default=[0.5, 1.0])
    ap.add_argument("--json", type=Path)
    ap.add_argument("--expert-only", action="store_true", help="only the corrective expert's own successes")
    args = ap.parse_args()
    from dmlram.core.params import load_params

    params = load_params()
    start = time.perf_counter()
    result = {"cpu": cpu_name(), "command": "PYTHONPATH=src python bench/dagger_curve.py " + " ".join(sys.argv[1:]),
              "fresh_conditions": params.rollout.fresh_conditions,
              "corrective_expert_successes": {d: expert(d, params) for d in args.datasets}}
    if not args.expert_only:
        result.update({"conditions_per_round": params.dagger.conditions,
                       "default": {"rounds": params.dagger.rounds, "beta": params.dagger.beta},
                       "successes_after_k_rounds": {d: {str(b): curve(d, params, args.rounds, b) for b in args.betas}
                                                    for d in args.datasets}})
    result["seconds"] = round(time.perf_counter() - start, 1)
    text = json.dumps(result, indent=2) + "\n"
    print(text)
    if args.json:
        args.json.write_text(text)


if __name__ == "__main__":
    main()
