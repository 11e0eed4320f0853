"""Perceive, then act, beyond the default: perceive@D's perception head (dmlram.models.perception,
taught on `--layouts` rendered layouts from `--camera`) in front of the privileged control with a
head (`--head`: `mlp` or `rf`, `dmlram.models.privileged.make_controller`; default the stages'
`privileged.regressor`), before and after `--rounds` DAgger rounds of that controller (the rounds
dagger@D runs, with true task features). Each is rolled out from the `rollout.fresh_conditions`
fresh conditions as rollout_baselines@D rolls `perceived` out: beside its blind control
(`perceived_blind`: another episode's instruction, McNemar's exact test on the paired
conditions), the instruction swap (the same worlds with the other object named: `swapped` counts
lifts of the object then named) and the controller given the true features. With
`--rounds <dagger.rounds>` and the default head, layouts and camera it repeats the stage's numbers.

    cd <a project after `dvc repro`> && PYTHONPATH=src python <this repo>/bench/perceive_then_act.py \\
        [--dataset sim_bridge] [--camera wrist] [--layouts 1000] [--head mlp] [--rounds 3] [--json PATH]
"""

import argparse
import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from privileged_head import make_head  # noqa: E402
from repro import cpu_name, report  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="sim_bridge")
    ap.add_argument("--camera", default=None, help="the camera perception reads (default: perception.camera's for the scene)")
    ap.add_argument("--layouts", type=int, default=None, help="rendered layouts (default: perception.layouts)")
    ap.add_argument("--epochs", type=int, default=None, help="perception's epochs (default: perception.epochs)")
    ap.add_argument("--head", default=None, help="the controller's head: mlp or rf (default: the stages' privileged.regressor)")
    ap.add_argument("--rounds", type=int, default=3, help="DAgger rounds of the controller (true task features)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    import torch

    from dmlram.analysis.rollout.closed_loop import EPISODES_TOGETHER, run_rollouts
    from dmlram.analysis.rollout.conditions import fresh_conditions
    from dmlram.analysis.rollout.dagger import dagger_rounds, privileged_learner
    from dmlram.analysis.rollout.policies import Blind, PerceivedPolicy
    from dmlram.analysis.rollout.stats import mcnemar
    from dmlram.core import layout
    from dmlram.core.params import load_params
    from dmlram.data.language import Instructions, not_run_reason
    from dmlram.features.maps import MapEmbedder
    from dmlram.models.perception import fit_perception, perception_camera
    from dmlram.sources.layouts import render_layouts
    from dmlram.sources.tasks import instruction_vocabulary

    params = load_params()
    torch.set_num_threads(1)  # as perceive@D
    d = args.dataset
    cfg = params.dataset(d)
    hp = params.perception.model_copy(update={k: v for k, v in (("layouts", args.layouts), ("epochs", args.epochs)) if v})
    camera = args.camera or perception_camera(cfg, hp)
    seen_cfg = cfg.model_copy(update={"camera": camera})
    start = time.perf_counter()
    args.head = args.head or params.controller(cfg)
    result = {"cpu": cpu_name(), "command": "PYTHONPATH=src python bench/perceive_then_act.py " + " ".join(sys.argv[1:]),
              "dataset": d, "camera": camera, "layouts": hp.layouts, "head": args.head}
    b = params.spatial.backbone
    maps_of = MapEmbedder(b, params.image.weights_for(b), (cfg.image_size, cfg.image_size), params.seed)
    rendered = render_layouts(seen_cfg, hp.layouts, embed=maps_of.maps)  # as perceive@D: maps where rendered
    maps = rendered["frames"]
    result["render_and_maps_s"] = round(time.perf_counter() - start, 1)
    text = Instructions(layout.language_dir(d), params.language.encoder) if not_run_reason(layout.language_dir(d)) is None else None
    t0 = time.perf_counter()
    net, result["perception"] = fit_perception(maps, rendered["task"], None if text is None else text.embed(rendered["instruction"]),
                                               rendered["layout"], hp, params.seed)
    result["perception"]["fit_s"] = round(time.perf_counter() - t0, 1)
    print(d, "perception", result["perception"], flush=True)
    learner = privileged_learner(d, params)
    if args.head != params.controller(cfg):
        learner.fit = lambda x, y: make_head(args.head, params).fit(x, y)
        learner.refit()  # on the demonstrations' rows alone, with this head
    fresh = fresh_conditions(cfg, params.rollout.fresh_conditions)

    def closed_loop(label: str) -> None:
        def seen():
            return PerceivedPolicy(learner.policy(), net, maps_of, text, camera)

        policies = {"privileged": learner.policy(), "perceived": seen()}
        if text is not None:
            policies["perceived_blind"] = Blind(seen(), instruction_vocabulary(cfg.scene))
        rows, _, _ = run_rollouts(seen_cfg, fresh, policies, film_policy=None)
        out = {name: int(sum(r["success"] for r in rs)) for name, rs in rows.items()}
        if text is not None:
            swapped, _, _ = run_rollouts(seen_cfg, [dataclasses.replace(c, swap=True) for c in fresh], {"perceived": seen()},
                                         film_policy=None)
            out["perceived_swapped"] = int(sum(r["success"] for r in swapped["perceived"]))
            out["perceived_vs_blind"] = mcnemar(rows["perceived"], rows["perceived_blind"])
        result.setdefault("closed_loop", {})[label] = {"conditions": len(fresh), **out}
        print(d, label, result["closed_loop"][label], flush=True)

    closed_loop("0 rounds")
    if args.rounds:
        dagger_rounds(cfg, learner, rounds=args.rounds, conditions=params.dagger.conditions, beta=params.dagger.beta,
                      chunk=EPISODES_TOGETHER)
        closed_loop(f"{args.rounds} rounds")
    report(result, start, args.json)


if __name__ == "__main__":
    main()
