"""DAgger (Ross et al., 2011): roll the policy out, label every state it visits with the
corrective expert (`dmlram.sources.expert.CorrectiveExpert`: the scripted expert's action for
that state, re-planned from it), refit on the demonstrations and every label so far, and again.
A policy trained only on the expert's own states drifts off them and meets states nobody taught
it; the labels of those states are what it lacks.

A learner says what a visited state is to its model and how it refits: `PrivilegedLearner` (the
privileged control: the state window and the task features) and `SpatialLearner` (the
spatial variant: each visited frame's maps and the state window, appended to the train
episodes' windows as episodes of their own).

Each round starts from initial conditions of its own (sim episode indices from DAGGER_OFFSET:
above any dataset's episodes, below the fresh conditions' FRESH_OFFSET), so the rollouts that
judge the result (the test episodes' starts and the fresh conditions) never trained it."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from dmlram.analysis.rollout.conditions import FRESH_OFFSET, InitialCondition
from dmlram.core.errors import ContractError
from dmlram.core.params import MAX_DAGGER_CONDITIONS

log = logging.getLogger(__name__)

DAGGER_OFFSET = 500_000
ROUND_STRIDE = MAX_DAGGER_CONDITIONS  # sim indices per round: dagger.conditions is at most this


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
          ) -> tuple[list[list], list]:
    """`policy` (one that records what it read: `record(episodes)`, then `visited[i]` per step)
    from every condition, each step played by the expert instead with probability
    `expert_share`, `chunk` worlds stepped together per forked worker (`parallel_map`): (each
    episode's visited inputs, step by step; each episode's Rollout, with the expert's labels)."""
    from dmlram.core.parallel import parallel_map

    def run(start: int):
        from dmlram.sources.lockstep import run_lockstep
        from dmlram.sources.scene import Scene
        from dmlram.sources.tasks import episode_rng

        mine = conditions[start:start + chunk]
        scenes = [Scene.of(cfg) for _ in mine]
        try:
            policy.reset(len(mine))
            policy.record(len(mine))
            rollouts = run_lockstep(scenes, [episode_rng(c.seed, c.index) for c in mine], policy,
                                    images=policy.needs_images, label=True, expert_share=expert_share)
        finally:
            for scene in scenes:
                scene.close()
        for steps, r in zip(policy.visited, rollouts):
            if len(steps) != r.steps or r.labels is None or len(r.labels) != r.steps:
                raise ContractError(f"DAgger: {len(steps)} recorded inputs for {r.steps} labelled steps")
        return policy.visited, rollouts

    parts = parallel_map(run, list(range(0, len(conditions), chunk)))
    return [v for p in parts for v in p[0]], [r for p in parts for r in p[1]]


def standardised_labels(rollouts, norm: dict) -> np.ndarray:
    """Every rollout's expert labels, in order, standardised as the window stage standardises targets."""
    a_mean, a_std = np.asarray(norm["action_mean"], np.float32), np.asarray(norm["action_std"], np.float32)
    return ((np.concatenate([r.labels for r in rollouts]) - a_mean) / a_std).astype(np.float32)


class PrivilegedLearner:
    """The privileged control as DAgger's learner: a visited state is its input row (the
    state window and the task features, `PrivilegedPolicy.visited`); each refit is `fit(x, y)` on
    the demonstrations' rows and every label so far."""

    def __init__(self, make_policy, fit, x: np.ndarray, y: np.ndarray, model, norm: dict):
        self.make_policy, self.fit, self.norm, self.model = make_policy, fit, norm, model
        self.xs, self.ys = [x], [y]
        self.demonstration_rows = len(x)

    def policy(self):
        return self.make_policy(self.model)

    def add(self, visited: list[list], rollouts: list) -> int:
        self.xs.append(np.concatenate([np.stack(steps) for steps in visited]))
        self.ys.append(standardised_labels(rollouts, self.norm))
        return len(self.xs[-1])

    def refit(self) -> dict:
        self.model = self.fit(np.concatenate(self.xs), np.concatenate(self.ys))
        return {"rows_fitted": int(sum(len(x) for x in self.xs))}


class SpatialLearner:
    """The spatial variant as DAgger's learner: a visited state is the new frame's maps and the
    state window (`RecordedFrames.visited`); each round's episodes join the windows as train
    episodes of their own (frames t-2..t padded at the start as the window stage pads them, the
    expert's label as the target, the episode's instruction), and each refit is the project's fit
    (`SpatialModel.fit`, early stopping on the val episodes) on the train episodes and every
    episode visited so far, with the seed of train_spatial's replicate 0."""

    def __init__(self, make_policy, maps: np.ndarray, windows, hp, net, seed: int, instructions=None,
                 start: str | None = None, info: dict | None = None):
        """`instructions`: the language twin's (`data.language.Instructions`) and the window rows'
        (`WindowInstructions`), or None for a model that reads no instruction. `start`, `info`:
        the name of the model the rounds start from and what its file says (None: not from a file)."""
        self.make_policy, self.maps, self.windows, self.hp, self.net, self.seed = make_policy, maps, windows, hp, net, seed
        self.start, self.info = start, info
        self.table, self.instruction = instructions if instructions is not None else (None, None)
        self.fitted = None
        self.demonstration_rows = int(windows.mask("train").sum())
        self._next_episode = int(windows.episode.max()) + 1 if len(windows) else 0

    def policy(self):
        return RecordedFrames(self.make_policy(self.net))

    def add(self, visited: list[list], rollouts: list) -> int:
        from dmlram.data.windows import FRAMES, history_index

        steps = [len(v) for v in visited]
        episode = np.repeat(np.arange(self._next_episode, self._next_episode + len(visited)), steps)
        self._next_episode += len(visited)
        frame_rows = len(self.maps) + history_index(episode, FRAMES)
        self.maps = np.concatenate([self.maps] + [np.stack([m for m, _ in v]) for v in visited if v])
        target = standardised_labels(rollouts, self.windows.norm)
        w = self.windows
        added = dataclasses.replace(
            w, episode=episode.astype(w.episode.dtype), step=np.concatenate([np.arange(n) for n in steps]).astype(w.step.dtype),
            split=np.full(len(episode), "train", dtype=w.split.dtype), fold=np.zeros(len(episode), w.fold.dtype),
            frame_rows=frame_rows.astype(w.frame_rows.dtype),
            state=np.stack([s for v in visited for _, s in v]).astype(w.state.dtype), target=target,
            # the spatial head reads neither: the played action is not the label
            prev_action=np.full_like(target, np.nan), action=np.concatenate([r.labels for r in rollouts]))
        self.windows = dataclasses.replace(w, **{f.name: np.concatenate([getattr(w, f.name), getattr(added, f.name)])
                                                 for f in dataclasses.fields(w) if f.name != "norm"})
        if self.instruction is not None:
            from dmlram.data.language import WindowInstructions

            ids = self.table.ids_of([r.instruction for r in rollouts])
            self.instruction = WindowInstructions(np.concatenate([self.instruction.ids, np.repeat(ids, steps)]),
                                                  self.instruction.embeddings)
        return len(episode)

    def refit(self) -> dict:
        from dmlram.core.params import replicate_seed
        from dmlram.models.spatial import Maps, SpatialModel

        w = self.windows
        model = SpatialModel(Maps(self.maps), w, self.hp, self.instruction)
        self.fitted = model.fit(np.flatnonzero(w.mask("train")), np.flatnonzero(w.mask("val")), replicate_seed(self.seed, 0))
        self.net = self.fitted.model
        return {"rows_fitted": int(w.mask("train").sum()), "epochs": len(self.fitted.history)}


class RecordedFrames:
    """A FramesPolicy (the spatial variant) as a rollout policy that records, per episode and
    step, the new frame's input (its maps) and the standardised state window it acted on."""

    embedder = None  # it computes its own maps (no Together: one policy per rollout)

    def __init__(self, policy):
        self.policy, self.needs_images, self.visited = policy, True, None

    def reset(self, episodes: int) -> None:
        self.policy.reset(episodes)

    def record(self, episodes: int) -> None:
        self.visited = [[] for _ in range(episodes)]

    def instruct(self, instructions: list[str]) -> None:
        self.policy.instruct(instructions)

    def __call__(self, which: list[int], rgbs, states) -> list[np.ndarray]:
        from dmlram.analysis.rollout.policies import to_command

        inputs = self.policy.inputs(rgbs)
        raw = self.policy.select_action(rgbs, states, episodes=which, embedded=inputs)
        for i, x in zip(which, inputs):
            self.visited[i].append((x, np.concatenate(list(self.policy.states[i])).astype(np.float32)))
        return [to_command(a) for a in raw]


def dagger_rounds(cfg, learner, *, rounds: int, conditions: int, beta: float, chunk: int, after_round=None) -> list[dict]:
    """`rounds` DAgger rounds of `learner` (PrivilegedLearner, SpatialLearner): round r rolls out
    `learner.policy()` from its own conditions, each step played by the expert instead with
    probability beta ** (r - 1) (Ross et al.'s mixture: round 1 mostly the expert's own states,
    then more and more the learner's), adds the visited states with the expert's labels and
    refits on everything so far. Returns one record per round: the rolled-out mixture's
    successes, the rows it added, what the refit says. `after_round(r, learner)`, if given, is
    called after each refit (bench/dagger_curve.py rolls out each round's model)."""
    record = []
    for r in range(1, rounds + 1):
        share = beta ** (r - 1)
        visited, rollouts = visit(cfg, round_conditions(cfg, r, conditions), learner.policy(), chunk, share)
        added = learner.add(visited, rollouts)
        successes = sum(x.success for x in rollouts)
        record.append({"round": r, "conditions": conditions, "expert_share": share, "successes": int(successes),
                       "rows_added": int(added), **learner.refit()})
        log.info("DAgger round %d (expert share %.2f): %d of %d lifted, %d states labelled", r, share, successes,
                 conditions, added)
        if after_round is not None:
            after_round(r, learner)
    return record


def privileged_learner(d: str, params) -> PrivilegedLearner:
    """The privileged control of dataset `d` as the rounds start from it: train_privileged's
    replicate 0, the demonstrations' train rows as it was fitted on them, its head's refit."""
    from dmlram.analysis.rollout.policies import PrivilegedPolicy
    from dmlram.core import layout
    from dmlram.data.windows import WindowStore, read_norm, read_window_index
    from dmlram.deploy.policy import HeadlinePolicy
    from dmlram.models.privileged import PrivilegedModel, task_rows
    from dmlram.models.state import STATE_COLUMNS, cache_parts, load_estimator

    head = params.controller(params.dataset(d))
    index = read_window_index(layout.windows_dir(d))
    store = WindowStore(layout.windows_dir(d), STATE_COLUMNS, cache_parts(head, params.state))
    demos = PrivilegedModel(head, store, params, task_rows(layout.raw_dir(d), index.episode))
    x, y = demos.xy(demos.rows_for_fit(np.flatnonzero(index.mask("train")), params.seed))
    states = HeadlinePolicy.from_pretrained(layout.headline_dir(d), "state_only")  # the state window, once

    def make_policy(model):
        return PrivilegedPolicy(states, model)

    def fit(xs, ys):
        return demos.make_head(params.seed).fit(xs, ys)

    return PrivilegedLearner(make_policy, fit, x, y, load_estimator(layout.model_path(d, layout.PRIVILEGED)),
                             read_norm(layout.windows_dir(d)))


def spatial_start(d: str) -> str:
    """The model the spatial variant's DAgger rounds start from and refit, of dataset `d`: the
    language twin where the instructions vary (only it can tell the objects apart), else spatial."""
    from dmlram.core import layout
    from dmlram.data.language import not_run_reason

    return layout.SPATIAL_LANGUAGE if not_run_reason(layout.language_dir(d)) is None else layout.SPATIAL


def spatial_learner(d: str, params) -> SpatialLearner:
    """train_spatial's replicate 0 of `spatial_start(d)` with the maps of every frame it was
    trained on (by the map embedder its file describes) and the windows."""
    from dmlram.core import layout
    from dmlram.data.language import Instructions
    from dmlram.data.windows import read_norm, read_windows
    from dmlram.models.spatial import SpatialPolicy, dataset_maps

    start = spatial_start(d)
    path = layout.model_path(d, start)
    if not path.is_file():
        raise ContractError(f"{path}: not found; run `dvc repro` (train_spatial writes it)")
    first = SpatialPolicy.from_files(path, read_norm(layout.windows_dir(d)), layout.language_dir(d))
    windows = read_windows(layout.windows_dir(d))
    instructions = None
    if first.encoder is not None:
        table = Instructions(layout.language_dir(d), first.info["text_encoder"]["encoder"])
        instructions = (table, table.for_windows(windows.frame_rows))

    def make_policy(net):
        return SpatialPolicy(net, first.norm, first.embedder, first.encoder)

    return SpatialLearner(make_policy, dataset_maps(layout.raw_dir(d), first.embedder), windows, params.spatial,
                          first.model, params.seed, instructions, start=start, info=first.info)
