"""The scripted expert: the scene's noisy pick-and-place plan for one episode, with its lean
(the module docstring of dmlram.sources.scene describes it)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from dmlram.sources.robots import MAX_STEP_TILT, MAX_STEP_YAW, TILT_MAX

if TYPE_CHECKING:
    from dmlram.sources.scene import Scene


class ScriptedPolicy:
    """The scene's scripted noisy pick-and-place for one episode (made by `Scene.start_episode`):
    waypoints through `Scene._plan`, a per-episode lean, xyz noise from the episode's stream
    and wrist noise from its child stream. `next_action()` gives the next raw action (float64)
    or None when the plan is done; call it once per step, before `apply_action`."""

    def __init__(self, scene: Scene, rng: np.random.Generator, tilt_rng: np.random.Generator, body: int):
        self.scene, self.rng, self.tilt_rng = scene, rng, tilt_rng
        self.plan = scene._plan(body)  # the pick-and-place of `body` (the named object, in the recorded episodes)
        self.most_lean = TILT_MAX * float(tilt_rng.uniform(0.8, 1.2))  # this operator's habit
        self.phase, self.held = 0, 0
        self._acted = False

    @property
    def done(self) -> bool:
        return self.phase >= len(self.plan)

    def _advance(self) -> None:
        """After a step: hold at the waypoint reached, or move on to the next."""
        s = self.scene
        goal, yaw, _, hold = self.plan[self.phase]
        reached = (np.linalg.norm(goal - s._tip_offset() - s.ee_target) < 0.01
                   and abs(yaw - s.yaw_target) < 0.02
                   and np.abs(s._lean(goal, self.phase, self.most_lean) - s.tilt_target).max() < MAX_STEP_TILT)
        self.held = self.held + 1 if reached else 0
        if reached and self.held > hold:
            self.phase, self.held = self.phase + 1, 0

    def next_action(self) -> np.ndarray | None:
        if self._acted:
            self._advance()
        if self.done:
            return None
        s = self.scene
        goal, yaw, grip, _ = self.plan[self.phase]
        step = s.robot.max_step_xyz
        # the wrist's noise stops within 1 cm of a waypoint, so the fingers close and open level
        moving = bool(np.linalg.norm(goal - s.ee_target - s._tip_offset()) > 0.01)
        dyaw = float(np.clip(yaw - s.yaw_target, -MAX_STEP_YAW, MAX_STEP_YAW))
        lean = s._lean(goal, self.phase, self.most_lean)
        dtilt = np.clip(lean - s.tilt_target, -MAX_STEP_TILT, MAX_STEP_TILT)
        dtilt = dtilt + self.tilt_rng.normal(0, s.noise * MAX_STEP_TILT, 2) * moving
        # xyz chases the fingertips' goal at the new orientation, so leaning the wrist
        # does not swing the fingertips off their path
        yaw_next, tilt_next = s.yaw_target + dyaw, s.tilt_target + dtilt
        delta = np.clip(goal - s._tip_offset(yaw_next, tilt_next) - s.ee_target, -step, step)
        delta = delta + self.rng.normal(0, s.noise * step, 3) * (np.abs(delta) > 1e-3).any()
        self._acted = True
        return np.array([*delta, *dtilt, dyaw, grip], dtype=np.float64)

    def __call__(self, rgb, state) -> np.ndarray | None:
        return self.next_action()
