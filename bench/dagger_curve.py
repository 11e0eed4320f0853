"""Closed-loop success against the number of DAgger rounds, of the privileged control and of the
spatial variant, and, for the privileged control, what the rounds would give if the expert drove
every step (more clean demonstrations, no learner states: beta 1), on the fresh conditions the
rollouts use.

    cd <a project after `dvc repro`> && PYTHONPATH=src python <this repo>/bench/dagger_curve.py \\
        [--datasets sim_kuka sim_bridge] [--learners privileged spatial] [--rounds 3] \\
        [--betas 0.5 1.0] [--expert-only] [--json PATH]

For each dataset, learner, beta and k = 0..rounds: the model after k rounds (k = 0: the model the
stage starts from; `dagger.conditions` conditions per round, as dagger@D and dagger_spatial@D run
them) rolled out from the `rollout.fresh_conditions` fresh conditions. The model after
`dagger.rounds` rounds at `dagger.beta` is the one the rollouts call privileged_dagger (and
spatial_dagger, or spatial_language_dagger where the instructions vary): its count here must be
the one in metrics/rollouts/<D>.json. This takes many minutes. First, the corrective expert's own
successes from the same conditions (every step its label, as rollout_baselines rolls out `corrective_expert`; the scripted
policy's are in metrics/rollouts/<D>.json). The forest's numbers depend on the CPU only through time (named in
the output); an MLP head's (privileged.regressor) on its BLAS kernels' last bits too.
"""

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from repro import cpu_name, report  # noqa: E402


def curve(d: str, params, learner_kind: str, rounds: int, beta: float) -> list[int]:
    import torch

    from dmlram.analysis.rollout.dagger import privileged_learner, spatial_learner

    torch.set_num_threads(1)  # as the stages
    learner = privileged_learner(d, params) if learner_kind == "privileged" else spatial_learner(d, params)
    return successes_by_round(d, params, learner, rounds, beta, f"{learner_kind} beta {beta}")


def successes_by_round(d: str, params, learner, rounds: int, beta: float, label: str, validation: bool = False) -> list[int]:
    """`learner`'s successes from the fresh conditions (`validation`: as many from
    VALIDATION_OFFSET, the ones to choose on) before and after each of `rounds` DAgger rounds at
    `beta` (`dagger.conditions` conditions a round, as the stages run them)."""
    from dmlram.analysis.rollout.closed_loop import EPISODES_TOGETHER
    from dmlram.analysis.rollout.conditions import FRESH_OFFSET, VALIDATION_OFFSET, fresh_conditions
    from dmlram.analysis.rollout.dagger import dagger_rounds, visit

    cfg = params.dataset(d)
    fresh = fresh_conditions(cfg, params.rollout.fresh_conditions, VALIDATION_OFFSET if validation else FRESH_OFFSET)
    out = []

    def evaluate(k: int, learner) -> None:
        _, rollouts = visit(cfg, fresh, learner.policy(), EPISODES_TOGETHER)
        out.append(int(sum(r.success for r in rollouts)))
        print(f"{d} {label} after {k} rounds: {out[-1]} of {len(fresh)}", flush=True)

    evaluate(0, learner)
    dagger_rounds(cfg, learner, rounds=rounds, conditions=params.dagger.conditions, beta=beta, chunk=EPISODES_TOGETHER,
                  after_round=evaluate)
    return out


def expert(d: str, params) -> int:
    """Successes of the corrective expert itself (every step its label) from the fresh conditions."""
    from dmlram.analysis.rollout.conditions import fresh_conditions
    from dmlram.analysis.rollout.policies import ExpertPolicy
    from dmlram.sources.lockstep import run_lockstep
    from dmlram.sources.scene import Scene
    from dmlram.sources.tasks import episode_rng

    cfg = params.dataset(d)
    fresh = fresh_conditions(cfg, params.rollout.fresh_conditions)
    scenes = [Scene.of(cfg) for _ in fresh]
    try:
        rollouts = run_lockstep(scenes, [episode_rng(c.seed, c.index) for c in fresh], ExpertPolicy(), images=False,
                                label=True, expert_share=1.0)
    finally:
        for scene in scenes:
            scene.close()
    return int(sum(r.success for r in rollouts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", nargs="+", default=["sim_kuka", "sim_bridge"])
    ap.add_argument("--learners", nargs="+", default=["privileged", "spatial"], choices=["privileged", "spatial"])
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
                       "successes_after_k_rounds": {
                           learner: {d: {str(b): curve(d, params, learner, args.rounds, b) for b in args.betas}
                                     for d in args.datasets} for learner in args.learners}})
    report(result, start, args.json)


if __name__ == "__main__":
    main()
