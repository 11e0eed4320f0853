"""DAgger (Ross et al., 2011) on the privileged control: roll the policy out, label every state it
visits with the corrective expert (`dmlram.sources.expert.CorrectiveExpert`: the scripted
expert's action for that state, re-planned from it), refit on the demonstrations and every label
so far, and again. A policy trained only on the expert's own states drifts off them and meets
states nobody taught it; the labels of those states are what it lacks.

Each round starts from initial conditions of its own (sim episode indices from DAGGER_OFFSET:
above any dataset's episodes, below the fresh conditions' FRESH_OFFSET), so the rollouts that
judge the result (the test episodes' starts and the fresh conditions) never trained it."""

from __future__ import annotations

import logging

import numpy as np

from dmlram.analysis.rollout.conditions import FRESH_OFFSET, InitialCondition
from dmlram.core.errors import ContractError

log = logging.getLogger(__name__)

DAGGER_OFFSET = 500_000
ROUND_STRIDE = 10_000  # indices per round: dagger.conditions is at most this


def round_conditions(cfg, round_: int, n: int) -> list[InitialCondition]:
    """The `n` initial conditions of DAgger round `round_` (1, 2, ...) of `cfg`'s scene and seed."""
    from dmlram.sources.tasks import source_id

    if cfg.episodes > DAGGER_OFFSET:
        raise ContractError(f"{cfg.episodes} episodes reach the DAgger rounds' sim indices ({DAGGER_OFFSET}...); "
                            "use fewer episodes or raise DAGGER_OFFSET in dmlram.analysis.rollout.dagger")
    first = DAGGER_OFFSET + (round_ - 1) * ROUND_STRIDE
    if n > ROUND_STRIDE or first + n > FRESH_OFFSET:
        raise ContractError(f"DAgger round {round_} of {n} conditions reaches the fresh conditions' indices")
    return [InitialCondition(None, source_id(cfg.scene, cfg.seed, first + k), first + k, cfg.seed, None)
            for k in range(n)]


def visit(cfg, conditions: list[InitialCondition], policy, chunk: int, expert_share: float = 0.0
          ) -> tuple[np.ndarray, np.ndarray, list[bool]]:
    """`policy` (a PrivilegedPolicy) from every condition, each step played by the expert instead
    with probability `expert_share`, `chunk` worlds stepped together per forked worker
    (`parallel_map`): (the policy's input rows of every step, the expert's raw action for each,
    each episode's success)."""
    from dmlram.core.parallel import parallel_map

    def run(start: int):
        from dmlram.sources.lockstep import run_lockstep
        from dmlram.sources.scene import Scene
        from dmlram.sources.tasks import episode_rng

        mine = conditions[start:start + chunk]
        scenes = [Scene(cfg.scene, cfg.image_size, cfg.max_steps, cfg.action_noise) for _ in mine]
        try:
            policy.reset(len(mine))
            policy.record(len(mine))
            rollouts = run_lockstep(scenes, [episode_rng(c.seed, c.index) for c in mine], policy, images=False,
                                    label=True, expert_share=expert_share)
        finally:
            for scene in scenes:
                scene.close()
        x = np.concatenate([np.stack(rows) for rows in policy.inputs])
        labels = np.concatenate([r.labels for r in rollouts])
        if len(x) != len(labels):
            raise ContractError(f"DAgger: {len(x)} input rows for {len(labels)} labelled steps")
        return x, labels, [r.success for r in rollouts]

    parts = parallel_map(run, list(range(0, len(conditions), chunk)))
    return (np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]),
            [s for p in parts for s in p[2]])


def dagger_rounds(cfg, make_policy, fit, x: np.ndarray, y: np.ndarray, model, *, rounds: int, conditions: int,
                  beta: float, norm: dict, chunk: int):
    """`rounds` DAgger rounds from `model` (fitted on the demonstrations' rows `x`, standardised
    targets `y`): round r rolls out `make_policy(model)` from its own conditions, each step
    played by the expert instead with probability beta ** (r - 1) (Ross et al.'s mixture: round
    1 the expert's own states, then more and more the learner's), standardises the expert's
    labels by `norm` and refits `fit(x, y)` on everything so far. Returns (the last model, one
    record per round: the rolled-out mixture's successes, the rows it added)."""
    a_mean, a_std = np.asarray(norm["action_mean"], np.float32), np.asarray(norm["action_std"], np.float32)
    xs, ys, record = [x], [y], []
    for r in range(1, rounds + 1):
        share = beta ** (r - 1)
        visited, labels, success = visit(cfg, round_conditions(cfg, r, conditions), make_policy(model), chunk, share)
        xs.append(visited)
        ys.append(((labels - a_mean) / a_std).astype(np.float32))
        model = fit(np.concatenate(xs), np.concatenate(ys))
        record.append({"round": r, "conditions": conditions, "expert_share": share, "successes": int(sum(success)),
                       "rows_added": int(len(visited)), "rows_fitted": int(sum(len(v) for v in xs))})
        log.info("DAgger round %d (expert share %.2f): %d of %d lifted, %d states labelled", r, share, sum(success),
                 conditions, len(visited))
    return model, record
