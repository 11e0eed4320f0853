"""Is the privileged control's ceiling the head's? The privileged control (a head given the
scene's task features, `dmlram.models.privileged`) refitted with each head on the same rows (the
demonstrations' train rows as train_privileged fits them), each rolled out from the
`rollout.fresh_conditions` fresh conditions, before and after `dagger.rounds` DAgger rounds at
`dagger.beta` (the rounds as dagger@D runs them, each refit with that head). The counts of the head
`privileged.regressor` names for a scene, at 0 and `dagger.rounds` rounds, are rollout@D's
`privileged` and `privileged_dagger` (the same fits).

    cd <a project after `dvc repro`> && PYTHONPATH=src python <this repo>/bench/privileged_head.py \\
        [--datasets sim_bridge sim_kuka] [--heads rf mlp] [--rounds 3] [--validation] [--json PATH]

Heads (`dmlram.models.privileged.make_controller`): `rf` the forest of `state.rf`; `mlp` the MLP of
`privileged.mlp` (scikit-learn's MLPRegressor on standardised inputs, early stopping on a 10% split).
The forest's numbers depend on the CPU only through time (named in the output); the MLP's fit goes
through the CPU's BLAS (one thread), whose last bits can differ from one instruction set to another.
Whichever head `privileged.regressor` names for a scene is what train_privileged and dagger@D fit.
"""

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from dagger_curve import successes_by_round  # noqa: E402
from repro import cpu_name, report  # noqa: E402


def make_head(name: str, params):
    from dmlram.models.privileged import make_controller

    if name not in ("rf", "mlp"):
        raise SystemExit(f"head {name}: not one of rf, mlp")
    return make_controller(name, params, params.seed)


def curve(d: str, params, head: str, rounds: int, validation: bool) -> list[int]:
    from dmlram.analysis.rollout.dagger import privileged_learner

    learner = privileged_learner(d, params)
    learner.fit = lambda x, y: make_head(head, params).fit(x, y)
    learner.refit()  # on the demonstrations' rows alone: the stage's fit, with this head
    return successes_by_round(d, params, learner, rounds, params.dagger.beta, f"privileged {head}", validation)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", nargs="+", default=["sim_bridge", "sim_kuka"])
    ap.add_argument("--heads", nargs="+", default=["rf", "mlp"])
    ap.add_argument("--rounds", type=int, default=None, help="DAgger rounds (default: dagger.rounds)")
    ap.add_argument("--validation", action="store_true",
                    help="roll out from as many conditions from VALIDATION_OFFSET instead: the ones to choose a head on")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    from dmlram.core.params import load_params

    params = load_params()
    rounds = params.dagger.rounds if args.rounds is None else args.rounds
    start = time.perf_counter()
    result = {"cpu": cpu_name(), "command": "PYTHONPATH=src python bench/privileged_head.py " + " ".join(sys.argv[1:]),
              "fresh_conditions": params.rollout.fresh_conditions, "dagger": {"rounds": rounds, "beta": params.dagger.beta,
                                                                             "conditions": params.dagger.conditions},
              "conditions": "validation (sim indices from 1,500,000)" if args.validation else "fresh (sim indices from 1,000,000)",
              "successes_after_k_rounds": {h: {d: curve(d, params, h, rounds, args.validation) for d in args.datasets}
                                           for h in args.heads}}
    report(result, start, args.json)


if __name__ == "__main__":
    main()
