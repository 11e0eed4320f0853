"""The scripted expert: the scene's noisy pick-and-place plan for one episode, with its lean
(the module docstring of dmlram.sources.scene describes it)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from dmlram.sources.robots import LIFT_SUCCESS_M, MAX_STEP_TILT, MAX_STEP_YAW, TILT_MAX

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
        # the wrist's noise stops within 1 cm of a waypoint, so the fingers close and open level
        moving = bool(np.linalg.norm(goal - s.ee_target - s._tip_offset()) > 0.01)
        noise = s.noise
        action = step_toward(s, goal, yaw, grip, s._lean(goal, self.phase, self.most_lean),
                             tilt_noise=lambda: self.tilt_rng.normal(0, noise * MAX_STEP_TILT, 2) * moving,
                             xyz_noise=lambda: self.rng.normal(0, noise * s.robot.max_step_xyz, 3))
        self._acted = True
        return action

    def __call__(self, rgb, state) -> np.ndarray | None:
        return self.next_action()


def step_toward(s: Scene, goal: np.ndarray, yaw: float, grip: float, lean: np.ndarray, *,
                tilt_noise=None, xyz_noise=None) -> np.ndarray:
    """The raw action (float64) that moves the scene's targets one step toward a waypoint: the
    fingertips toward `goal`, the wrist toward `yaw` and `lean`, the gripper to `grip`, each
    within its most per step; `tilt_noise()` / `xyz_noise()` (the scripted operator's) are added
    where given, the xyz noise only while the arm moves."""
    step = s.robot.max_step_xyz
    dyaw = float(np.clip(yaw - s.yaw_target, -MAX_STEP_YAW, MAX_STEP_YAW))
    dtilt = np.clip(lean - s.tilt_target, -MAX_STEP_TILT, MAX_STEP_TILT)
    if tilt_noise is not None:
        dtilt = dtilt + tilt_noise()
    # xyz chases the fingertips' goal at the new orientation, so leaning the wrist
    # does not swing the fingertips off their path
    yaw_next, tilt_next = s.yaw_target + dyaw, s.tilt_target + dtilt
    delta = np.clip(goal - s._tip_offset(yaw_next, tilt_next) - s.ee_target, -step, step)
    if xyz_noise is not None:
        delta = delta + xyz_noise() * (np.abs(delta) > 1e-3).any()
    return np.array([*delta, *dtilt, dyaw, grip], dtype=np.float64)


# The corrective expert's tolerances (m): how near counts as at a waypoint (the scripted policy's
# own 1 cm), how far from the place target an object counts as placed, and the states where it
# tries a grasp (fingertips this low above the grasp height and this near the object sideways).
AT, PLACED = 0.01, 0.03
TRY_BELOW, TRY_WITHIN = 0.02, 0.06
CLOSE_STEPS = 5  # steps the fingers close on the object before lifting (the scripted hold of 4, +1)
TRY_LIFT_STEPS = 5  # steps the grasp test lifts after closing
FUNNEL = 3.0  # on the way down, the height kept above the grasp per metre still to go sideways (m/m)


class CorrectiveExpert:
    """The scripted expert's action for the state the scene is in now, whatever led there (the
    DAgger label of a state a learned policy visits): the pick-and-place of `body` re-planned
    from the object's current pose at every step, its phase read from the state instead of from
    the plan's history, without noise and with the typical lean (`TILT_MAX`).

    Held (gripper closed, touching the object or within `TRY_WITHIN` of the fingertips): close for `CLOSE_STEPS`, lift, carry above the
    target, lower, open. Closed on nothing: open on the way to the object. Open: toward the object
    and down a funnel (the further off sideways, the higher it stays, so a few centimetres clear
    the object and none sends the arm back up), and close where closing grasps. Whether it grasps
    is tried, not guessed: near the object and low, the scene plays close-then-lift from a saved
    copy of the world and puts it back (`Scene.try_actions`), because what a grasp forgives (a bar
    held off-centre or askew) is the physics' to say; a stricter rule would label "do not close"
    where the demonstrations close and succeed, and teach a learner never to close. An object
    already released on the target: stay. `label()` once per step, before the step's action."""

    def __init__(self, scene: Scene, body: int):
        self.scene, self.body = scene, body
        self.closed_on = 0  # steps the gripper command has been closed

    def label(self) -> np.ndarray:
        s = self.scene
        rest_z = s._start_z[self.body]
        plan = s._plan(self.body, rest_z)
        obj = s._obj_pos(self.body)
        tips = s.ee_target + s._tip_offset()  # where the targets put the fingertips (the plan's frame)
        closed = s.gripper_cmd < 0.5
        self.closed_on = self.closed_on + 1 if closed else 0
        if closed and self.closed_on <= CLOSE_STEPS and obj[2] - rest_z < AT:
            return np.array([0, 0, 0, 0, 0, 0, 0.0])  # the fingers close where they are
        if closed and (s.touching(self.body) or np.linalg.norm(s.fingertips() - obj) < TRY_WITHIN):  # held
            if np.linalg.norm(tips[:2] - plan[4][0][:2]) >= AT:
                phase = 3 if tips[2] < plan[3][0][2] - AT and np.linalg.norm(tips[:2] - plan[3][0][:2]) < 2 * AT else 4
            else:
                phase = 5 if tips[2] > plan[5][0][2] + AT else 6
            goal, yaw, grip, _ = plan[phase]
            return step_toward(s, goal, yaw, grip, s._lean(goal, phase, TILT_MAX))
        if not closed and np.linalg.norm(obj[:2] - s.target_xy) < PLACED and obj[2] - rest_z < AT:
            return np.array([0, 0, 0, 0, 0, 0, 1.0])  # placed: nothing left to do
        (gx, gy, grasp_z), yaw = plan[1][0], plan[1][1]
        off = float(np.linalg.norm(tips[:2] - obj[:2]))
        if not closed and off < TRY_WITHIN and tips[2] < grasp_z + TRY_BELOW and self._grasps():
            return np.array([0, 0, 0, 0, 0, 0, 0.0])  # close here
        above = plan[0][0][2] - grasp_z
        goal = np.array([gx, gy, grasp_z + min(above, FUNNEL * max(0.0, off - AT))])
        # lean while far off sideways, as the scripted approach does (phase 0), level near the grasp
        return step_toward(s, goal, yaw, 1.0, s._lean(goal, 0 if off > AT else 1, TILT_MAX))

    def _grasps(self) -> bool:
        """Whether closing here, then lifting, lifts the object (tried on a copy of the world)."""
        s = self.scene
        close = np.array([0, 0, 0, 0, 0, 0, 0.0])
        lift = np.array([0, 0, s.robot.max_step_xyz, 0, 0, 0, 0.0])
        return s.try_actions([close] * CLOSE_STEPS + [lift] * TRY_LIFT_STEPS, self.body) > LIFT_SUCCESS_M
