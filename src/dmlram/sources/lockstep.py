"""The closed loop: episodes on their scenes stepped in lockstep, so that a policy acts on all of
them in one batch, and each episode's rollout record."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from dmlram.data.contract import decode_image
from dmlram.sources.robots import ACTION_NAMES, LIFT_SUCCESS_M

if TYPE_CHECKING:
    from dmlram.sources.scene import Scene


FIRST_FRAME = "first"  # `images`: render an episode's first frame only (a policy that reads no other)


def run_lockstep(scenes: list[Scene], rngs: list[np.random.Generator], policy: Callable | None = None, *,
                 images: bool | str | list = True, keep_frames: list[bool] | None = None,
                 swaps: list[bool] | None = None, take: str = "named", label: bool = False,
                 expert_share: float = 0.0) -> list[Rollout]:
    """`Scene.run_policy` for several episodes at once, one scene (PyBullet world) each, stepped
    together so that a policy can act on all of them in one batch: `policy(which, rgbs, states)`
    gets the indices (into `scenes`) of the episodes still running and their observations, and
    returns one action (or None: that episode stops) for each. Each episode's outcome is what
    `run_policy` on its own gives with the same actions. `policy=None`: each scene's scripted
    policy. `images` (one for all, or one per scene): whether that episode's frames are rendered
    for the policy (its rgb is None otherwise), or FIRST_FRAME: its first only. A policy with an
    `instruct(instructions)` method is given each episode's instruction (one per scene) before the
    first step, and one with a `brief(tasks)` method each episode's `Scene.task_features` (the
    privileged control).
    `swaps` (one per scene): that episode's world with the other object named (bridge).
    `take`: the object the scripted policy goes for (`Scene.start_episode`). `label`: each
    rollout's `labels` hold the expert's action for every state the policy met
    (`dmlram.sources.expert.CorrectiveExpert`: DAgger's labels), and each step plays that label
    instead of the policy's action with probability `expert_share` (DAgger's beta; drawn from a
    child of the episode's generator, so the same episode mixes the same steps)."""
    if len(scenes) != len(rngs) or len({id(s) for s in scenes}) != len(scenes):
        raise ValueError("one distinct scene per episode")
    if expert_share > 0 and not label:
        raise ValueError("expert_share plays the expert's labels: it needs label=True")
    keep = list(keep_frames) if keep_frames is not None else [False] * len(scenes)
    render = list(images) if isinstance(images, (list, tuple)) else [images] * len(scenes)
    if len(keep) != len(scenes) or len(render) != len(scenes):
        raise ValueError("images and keep_frames need one entry per scene")
    swap = list(swaps) if swaps is not None else [False] * len(scenes)
    loops = [_ClosedLoop(scene, rng, k, s, take, label) for scene, rng, k, s in zip(scenes, rngs, keep, swap)]
    if policy is not None and hasattr(policy, "instruct"):  # a policy that reads the instruction gets each episode's
        policy.instruct([loop.instruction for loop in loops])
    if policy is not None and hasattr(policy, "brief"):  # a privileged one, what the scene knows of the task
        policy.brief(np.stack([loop.scene.task_features() for loop in loops]))
    active = list(range(len(loops)))
    while active:
        observed = [loops[i].observe(_renders(render[i], loops[i])) for i in active]
        rgbs, states = [o[0] for o in observed], [o[1] for o in observed]
        if policy is None:
            actions = [loops[i].script(rgb, state) for i, rgb, state in zip(active, rgbs, states)]
        else:
            actions = list(policy(list(active), rgbs, states))
            if len(actions) != len(active):
                raise ValueError(f"the policy gave {len(actions)} actions for {len(active)} episodes")
        for i, action in zip(active, actions):
            loop = loops[i]
            if loop.expert is not None and action is not None and loop.mix.random() < expert_share:
                action = loop._label
            loop.act(action)
        active = [i for i in active if not loops[i].finished]
    return [loop.result(scripted=policy is None) for loop in loops]


def _renders(mode, loop) -> bool:
    """Whether an episode's frame is rendered this step: always (True), never (False), or only
    before its first action (FIRST_FRAME)."""
    return not loop.actions if mode == FIRST_FRAME else bool(mode)


class _ClosedLoop:
    """One closed-loop episode on its scene: observations, actions through `apply_action`, and
    the scene's success rule, with a step's lift counting while the gripper command is closed;
    and, for the grounding evaluation, every object's most lift and the fingertips' closest
    approach to it (the named object first)."""

    def __init__(self, scene: Scene, rng: np.random.Generator, keep_frames: bool, swap: bool = False,
                 take: str = "named", label: bool = False):
        from dmlram.sources.expert import CorrectiveExpert

        self.scene, self.keep_frames = scene, keep_frames
        self.script = scene.start_episode(rng, swap=swap, take=take)
        self.expert = CorrectiveExpert(scene, scene.obj) if label else None
        self.mix = rng.spawn(1)[0] if label else None  # which steps the expert plays (run_lockstep's expert_share)
        self.labels, self._label = [], None
        self.instruction = scene.instruction
        self.frames, self.actions = [], []
        self.lifted_max, self.lift_step = 0.0, None
        self.bodies = [scene.obj] + [b for b in scene.objects if b != scene.obj]
        self.lifted = [0.0] * len(self.bodies)
        self.closest = [self._distance(b) for b in self.bodies]
        self.finished = scene.max_steps <= 0
        self._rgb = None

    def observe(self, images: bool) -> tuple[np.ndarray | None, np.ndarray]:
        s = self.scene
        self._rgb = decode_image(s._image()) if images or self.keep_frames else None
        self._label = self.expert.label() if self.expert is not None else None
        return (self._rgb if images else None), s._state()

    def act(self, action) -> None:
        if action is None:
            self.finished = True
            return
        if self.keep_frames:
            self.frames.append(self._rgb)
        if self._label is not None:
            self.labels.append(self._label.astype(np.float32))
        action = np.asarray(action, dtype=np.float64)
        self.actions.append(action.astype(np.float32))
        lift = self.scene.apply_action(action)
        if self.scene.gripper_cmd < 0.5:
            self.lifted_max = max(self.lifted_max, lift)
            if self.lift_step is None and lift > LIFT_SUCCESS_M:
                self.lift_step = len(self.actions)
            self.lifted = [max(m, self.scene.lift(b)) for m, b in zip(self.lifted, self.bodies)]
        self.closest = [min(m, self._distance(b)) for m, b in zip(self.closest, self.bodies)]
        self.finished = len(self.actions) >= self.scene.max_steps

    def _distance(self, body: int) -> float:
        return float(np.linalg.norm(self.scene.fingertips() - self.scene._obj_pos(body)))

    def result(self, scripted: bool) -> Rollout:
        s = self.scene
        if self.keep_frames:
            self.frames.append(decode_image(s._image()))
        info = s.outcome(self.lifted_max)
        return Rollout(success=info["success"], lift_m=info["lift_m"], place_error_m=info["place_error_m"],
                       steps=len(self.actions), steps_to_lift=self.lift_step,
                       action=np.stack(self.actions) if self.actions else np.zeros((0, len(ACTION_NAMES)), np.float32),
                       frames=self.frames, completed_plan=self.script.done if scripted else None,
                       instruction=self.instruction, other_lift_m=[round(m, 4) for m in self.lifted[1:]],
                       closest_m=[round(m, 4) for m in self.closest],
                       labels=np.stack(self.labels) if self.labels else None)


@dataclass
class Rollout:
    """One closed-loop episode's outcome (`Scene.run_policy`)."""

    success: bool  # the scene's rule: the held object rose more than LIFT_SUCCESS_M
    lift_m: float  # the most it rose while the gripper was closed
    place_error_m: float  # final horizontal distance from the object to the place target
    steps: int  # actions played
    steps_to_lift: int | None  # actions played when it first rose more than LIFT_SUCCESS_M
    action: np.ndarray  # (steps, 7) float32, as played
    frames: list = field(default_factory=list)  # with keep_frames: observed frames and the last
    completed_plan: bool | None = None  # the scripted policy only
    instruction: str = ""  # the episode's instruction (the bridge scene names the object to take)
    other_lift_m: list = field(default_factory=list)  # the other objects' most rise while the gripper was closed
    closest_m: list = field(default_factory=list)  # the fingertips' closest approach to each object, the named one first
    labels: np.ndarray | None = None  # with label: (steps, 7) float32, the expert's action in each state met

    @property
    def outcome(self) -> str:
        """Which object was lifted: "named" (success), "other" (another object rose more than
        LIFT_SUCCESS_M) or "nothing"."""
        if self.success:
            return "named"
        return "other" if any(m > LIFT_SUCCESS_M for m in self.other_lift_m) else "nothing"
