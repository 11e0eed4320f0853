"""The closed-loop environment: PyBullet scenes that stand in for the paper's two datasets, and
the scripted noisy policy that drives them (the episodes `dmlram.sources.sim` records, and the
reference policy of the rollouts).

- `kuka`: a KUKA iiwa with its two-finger gripper (pybullet_data `kuka_with_gripper2.sdf`, as in
  pybullet's KukaGymEnv) picks a block out of a tray and drops it at another spot in the tray,
  from a fixed camera, like the Kuka/QT-Opt data.
- `bridge`: a Franka Panda does tabletop pick-and-place; object colour, size and pose, the
  place target and the camera pose vary per episode, like BridgeData's many scenes (the pose's
  ranges, or a camera on the hand instead: `data.<D>.camera`, `dmlram.core.cameras`). Two objects stand on the table, of different
  colours and shapes (cube, cylinder), and the episode's instruction names the one to put on the
  disc ("grab the red block", "put the green cylinder on the disc", ...: `TEMPLATES`): the
  language scene, where only the instruction tells which. The Panda is
  drawn with its collision meshes (`panda_urdf`): its visual meshes hold ~20x the triangles,
  which made each 128 px frame cost ~33 ms instead of ~5.5 ms and each world build 0.4 s, for a
  look that differs only in fine detail at these sizes (the physics uses the collision meshes
  either way).

Real physics does the grasp (friction between fingers and object; no constraint is attached).
Control runs at `CONTROL_HZ`; each step records the observation *before* the action, then the
action: the change of the end-effector targets that IK then drives to, xyz of the ee link (m),
roll/pitch (rad, about the gripper's own x/y axes, away from top-down) and yaw (rad, about the
vertical), and the gripper command (1 = open, 0 = close, the Bridge convention). The state's
ee_roll/ee_pitch/ee_yaw are the ee link's measured world Euler angles (top-down is roll near +-pi,
pitch near 0, so ee_roll wraps there).

The scripted policy goes above the object, down, closes, lifts, carries the object above the
target and puts it down. Like a teleoperator it tilts the wrist as well as turning it: while it
travels sideways to the point above the object and to the point above the target, it leans the
fingertips toward where it is going, in proportion to the distance still to go (`MAX_STEP_TILT`
per `max_step_xyz`: 2 rad/m on the iiwa, 1.5 on the Panda) up to `TILT_MAX` times a per-episode
factor (0.8-1.2), so the lean fades to level as it arrives; descending, grasping, lifting and
releasing it holds the gripper level (top-down). The tilt turns about the fingertips (the xyz
target compensates), so it does not swing them off their path. Roll and pitch move at most
`MAX_STEP_TILT` per step and carry small noisy corrections while the arm travels (none within
1 cm of a waypoint, so the fingers close and open level).

Everything is seeded per (seed, episode): same params, same bytes.

Closed loop: `Scene.run_policy(rng, policy)` rebuilds the world of the episode that `rng` seeds
(object, target and camera poses, the per-episode lean factor: the draws `run_episode` makes)
and lets `policy(rgb, state) -> action` choose every action, for the same `max_steps`, through
the same `apply_action` and the same success rule (`LIFT_SUCCESS_M`) as the scripted episodes.
`policy=None` plays the scene's own scripted policy (`ScriptedPolicy`), which reproduces the
recorded episode's success. `run_lockstep` steps several such episodes (one Scene each) together,
so that a policy can act on all of them in one batch.

The scene is split by job: the robots (`dmlram.sources.robots`), the world here (build, step,
render, observe, outcome), the scripted expert (`dmlram.sources.expert`), the closed loop
(`dmlram.sources.lockstep`) and the tasks and instructions, without pybullet
(`dmlram.sources.tasks`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pybullet as pb
import pybullet_data

from dmlram.core.cameras import CAMERAS, MOVING, CameraRange, WristCamera, camera_of
from dmlram.data.contract import Episode, encode_image
from dmlram.sources.expert import ScriptedPolicy
from dmlram.sources.lockstep import Rollout, run_lockstep
from dmlram.sources.robots import (
    ACTION_NAMES,
    GRIPPER_CLOSED,
    KUKA,
    LIFT_SUCCESS_M,
    MAX_STEP_TILT,
    PANDA,
    PHYSICS_HZ,
    SUBSTEPS,
    _connect_quietly,
    panda_urdf,
)
from dmlram.sources.tasks import (
    COLOURS,
    KUKA_INSTRUCTION,
    _two_objects,
    instruction_text,
    named_first,
    two_spots,
)


class Scene:
    """One PyBullet world; `run_episode` resets it and plays one scripted episode."""

    def __init__(self, scene: str, image_size: int, max_steps: int, action_noise: float, camera: str | None = None):
        """`camera`: one of the scene's (`dmlram.core.cameras.CAMERAS`), None for its first."""
        self.scene = scene
        self.camera_range = CAMERAS[scene][camera_of(scene, camera)]  # CameraRange, WristCamera or None (fixed)
        self.robot = KUKA if scene == "kuka" else PANDA
        self.image_size = image_size
        self.max_steps = max_steps
        self.noise = action_noise
        self.client = _connect_quietly()
        self.client.setAdditionalSearchPath(pybullet_data.getDataPath())
        self._observed = None  # the state measured before a `try_actions`, until the next step

    @classmethod
    def of(cls, cfg) -> Scene:
        """The scene of sim dataset config `cfg` (its scene, frame size, steps, noise and camera)."""
        return cls(cfg.scene, cfg.image_size, cfg.max_steps, cfg.action_noise, cfg.camera)

    def close(self) -> None:
        self.client.disconnect()

    # --- world -----------------------------------------------------------------------------
    def _build(self, rng: np.random.Generator, swap: bool = False) -> None:
        c = self.client
        c.resetSimulation()
        c.setGravity(0, 0, -9.81)
        c.setTimeStep(1.0 / PHYSICS_HZ)
        c.setPhysicsEngineParameter(deterministicOverlappingPairs=1)
        # no floor plane: nothing falls that far, and it would cost half the render time
        c.loadURDF("table/table.urdf", [0.5, 0.0, -0.82], c.getQuaternionFromEuler([0, 0, math.pi / 2]))
        self.table_z = -0.82 + 0.625  # table top
        if self.scene == "kuka":
            self.arm = c.loadSDF("kuka_iiwa/kuka_with_gripper2.sdf")[0]
            c.resetBasePositionAndOrientation(self.arm, [-0.1, 0.0, 0.07], [0, 0, 0, 1])
            self.tray = c.loadURDF("tray/tray.urdf", [0.64, 0.075, -0.19], [0, 0, 1, 0])
            self.surface_z = -0.19 + 0.01  # tray floor
            size = 1.0
            xy = np.array([0.58, 0.02]) + rng.uniform([-0.06, -0.08], [0.06, 0.08])
            self.obj = c.loadURDF("block.urdf", [xy[0], xy[1], self.surface_z + 0.03],
                                  c.getQuaternionFromEuler([0, 0, rng.uniform(-math.pi / 2, math.pi / 2)]))
            self.obj_half_height = 0.009  # block.urdf is a 0.10 x 0.018 x 0.018 m bar
            target = np.array([0.62, 0.12]) + rng.uniform(-0.04, 0.04, 2)
            self.camera = dict(target=[0.6, 0.05, -0.15], distance=0.95, yaw=90.0, pitch=-55.0)
            self.distractor, self.instruction = None, KUKA_INSTRUCTION
            self.objects = [self.obj]
        else:
            self.arm = c.loadURDF(panda_urdf(), [0.0, 0.0, self.table_z], useFixedBase=True)
            self.surface_z = self.table_z
            size = float(rng.uniform(0.8, 1.1))
            # two objects of other colours and shapes, their spots from one distribution; then a
            # coin says which the instruction names (`swap`: the other one, in the same world)
            spots = two_spots(rng)
            first = named_first(rng)
            looks = list(_two_objects(rng))  # (shape, colour) of the named object, then of the other
            looks = looks if first else looks[::-1]  # now in spot order
            bodies = [self._object(shape, colour, spot, size, rng) for (shape, colour), spot in zip(looks, spots)]
            named = (0 if first else 1) if not swap else (1 if first else 0)
            self.obj, self.distractor = bodies[named], bodies[1 - named]
            self.objects = bodies
            xy = spots[named]  # both stand on the same half: the place target's side is the same for either
            self.instruction = instruction_text(*looks[named], rng)
            self.obj_half_height = 0.025 * size
            side = -1.0 if xy[1] > 0 else 1.0  # place on the other side of the table
            target = np.array([0.5, side * 0.18]) + rng.uniform(-0.05, 0.05, 2)
            marker = c.createVisualShape(pb.GEOM_CYLINDER, radius=0.05, length=0.002,
                                         rgbaColor=[*rng.uniform(0.1, 1.0, 3), 1.0])
            c.createMultiBody(0, baseVisualShapeIndex=marker, basePosition=[target[0], target[1], self.surface_z + 0.001])
            # the wrist camera draws the moving camera's pose and leaves it unused (core.cameras)
            cam = self.camera_range if isinstance(self.camera_range, CameraRange) else MOVING
            self.camera = dict(
                target=[cam.centre_x + rng.uniform(-cam.jitter, cam.jitter), rng.uniform(-cam.jitter, cam.jitter),
                        self.surface_z],
                distance=float(rng.uniform(*cam.distance)), yaw=float(90 + rng.uniform(-cam.yaw, cam.yaw)),
                pitch=float(rng.uniform(*cam.pitch)),
            )
        for body in self.objects:
            for link in (-1, *range(c.getNumJoints(body))):
                c.changeDynamics(body, link, lateralFriction=1.5, spinningFriction=0.01)
        for j in self.robot.finger_joints:
            c.changeDynamics(self.arm, j, lateralFriction=1.5)
        self.target_xy = target
        self.obj_size = size
        for j, q in zip(self.robot.arm_joints, self.robot.home_joints):
            c.resetJointState(self.arm, j, q)
        for j, q in zip(self.robot.finger_joints, self.robot.finger_open):
            c.resetJointState(self.arm, j, q)
        self.view = c.computeViewMatrixFromYawPitchRoll(self.camera["target"], self.camera["distance"],
                                                        self.camera["yaw"], self.camera["pitch"], 0, 2)
        self.proj = c.computeProjectionMatrixFOV(55, 1.0, 0.05, 5.0)
        pos, orn = c.getLinkState(self.arm, self.robot.ee_link, computeForwardKinematics=True)[4:6]
        self.ee_target = np.array(pos, dtype=np.float64)
        self.yaw_target = float(c.getEulerFromQuaternion(orn)[2])
        self.tilt_target = np.zeros(2)  # roll, pitch about the gripper's own x, y axes; 0 = top-down
        self.gripper_cmd = 1.0
        self._observed = None
        self._drive()
        for _ in range(PHYSICS_HZ // 4):  # let objects settle
            c.stepSimulation()

    def _object(self, shape: str, colour: str, xy: np.ndarray, size: float, rng: np.random.Generator) -> int:
        """A 5 cm cube (pybullet_data's cube_small) or a cylinder of the same height and mass, at
        `xy` on the table, turned at random, in `colour` (its hue jittered per episode)."""
        c = self.client
        rgba = [*np.clip(np.array(COLOURS[colour]) + rng.uniform(-0.08, 0.08, 3), 0, 1), 1.0]
        z = self.surface_z + 0.03 * size
        orn = c.getQuaternionFromEuler([0, 0, rng.uniform(-math.pi / 2, math.pi / 2)])
        if shape == "cube":
            body = c.loadURDF("cube_small.urdf", [xy[0], xy[1], z], orn, globalScaling=size)
        else:
            radius, height = 0.022 * size, 0.05 * size
            body = c.createMultiBody(0.1, c.createCollisionShape(pb.GEOM_CYLINDER, radius=radius, height=height),
                                     c.createVisualShape(pb.GEOM_CYLINDER, radius=radius, length=height),
                                     [xy[0], xy[1], z], orn)
        c.changeVisualShape(body, -1, rgbaColor=rgba)
        return body

    def _level_orn(self, yaw: float) -> tuple[float, ...]:
        """The top-down gripper orientation at `yaw` (gripper z axis pointing down)."""
        euler = [0, -math.pi, yaw] if self.robot is KUKA else [math.pi, 0, yaw]
        return self.client.getQuaternionFromEuler(euler)

    def _target_orn(self, yaw: float | None = None, tilt: np.ndarray | None = None) -> tuple[float, ...]:
        """The level orientation at the yaw target, turned by the tilt target about the gripper's
        own axes: pitch about its y axis, then roll about its (new) x axis. `yaw`/`tilt` stand
        in for the current targets (to look at the orientation an action would set)."""
        roll, pitch = self.tilt_target if tilt is None else tilt
        c = self.client
        return c.multiplyTransforms([0, 0, 0], self._level_orn(self.yaw_target if yaw is None else yaw),
                                    [0, 0, 0], c.getQuaternionFromEuler([roll, pitch, 0]))[1]

    def _tip_offset(self, yaw: float | None = None, tilt: np.ndarray | None = None) -> np.ndarray:
        """World vector from the ee link to the fingertips' centre at the target orientation."""
        rot = np.reshape(self.client.getMatrixFromQuaternion(self._target_orn(yaw, tilt)), (3, 3))
        return rot[:, 2] * self.robot.tcp_drop

    def _lean(self, goal: np.ndarray, phase: int, most: float) -> np.ndarray:
        """The roll/pitch that leans the fingertips toward the waypoint while the arm travels to
        it sideways (approach, transport), fading to level as it gets there; level otherwise.
        The lean is proportional to the distance still to go, up to `most`, and so fades about as
        fast as the wrist may turn (`MAX_STEP_TILT`) while the arm closes in at its top speed."""
        if phase not in (0, 4):
            return np.zeros(2)
        to_go = (goal - (self.ee_target + self._tip_offset()))[:2]
        lean = min(most, MAX_STEP_TILT / self.robot.max_step_xyz * float(np.linalg.norm(to_go)))
        if lean < 1e-6:
            return np.zeros(2)
        dx, dy = to_go / np.linalg.norm(to_go)
        # a turn about the world axis (dy, -dx, 0) swings the down-pointing gripper axis toward
        # (dx, dy); for small angles it is that axis, in the level gripper frame, times the angle
        rot = np.reshape(self.client.getMatrixFromQuaternion(self._level_orn(self.yaw_target)), (3, 3))
        return (rot.T @ np.array([dy, -dx, 0.0]))[:2] * lean

    def _drive(self) -> None:
        c, r = self.client, self.robot
        orn = self._target_orn()
        q = c.calculateInverseKinematics(self.arm, r.ee_link, self.ee_target.tolist(), orn,
                                         maxNumIterations=50, residualThreshold=1e-4)
        movable = [i for i in range(c.getNumJoints(self.arm)) if c.getJointInfo(self.arm, i)[2] != pb.JOINT_FIXED]
        q_by_joint = dict(zip(movable, q))
        c.setJointMotorControlArray(self.arm, list(r.arm_joints), pb.POSITION_CONTROL,
                                    targetPositions=[q_by_joint[j] for j in r.arm_joints],
                                    forces=[r.arm_force] * len(r.arm_joints))
        fingers = np.array(r.finger_open) * self.gripper_cmd + np.array(r.finger_closed) * (1 - self.gripper_cmd)
        c.setJointMotorControlArray(self.arm, list(r.finger_joints), pb.POSITION_CONTROL,
                                    targetPositions=fingers.tolist(), forces=[r.finger_force] * len(fingers))

    # --- observation -----------------------------------------------------------------------
    def render(self) -> np.ndarray:
        """The camera's HxWx3 uint8 frame now (rendering does not touch the physics)."""
        w = h = self.image_size
        rgba = self.client.getCameraImage(w, h, *self.view_proj(), renderer=pb.ER_TINY_RENDERER,
                                          flags=pb.ER_NO_SEGMENTATION_MASK)[2]
        return np.reshape(rgba, (h, w, 4))[:, :, :3]

    def view_proj(self) -> tuple[list, list]:
        """The camera's view and projection matrices now: a wrist camera's where the hand is (its
        `view` and `proj`, set when the world is built, are the unused moving camera's)."""
        if not isinstance(self.camera_range, WristCamera):
            return self.view, self.proj
        cam, c = self.camera_range, self.client
        pos, orn = c.getLinkState(self.arm, self.robot.ee_link, computeForwardKinematics=True)[4:6]
        rot = np.reshape(c.getMatrixFromQuaternion(orn), (3, 3))
        eye = np.array(pos) + rot @ np.array([-cam.back, 0.0, self.robot.tcp_drop - cam.up])
        view = c.computeViewMatrix(eye.tolist(), (eye + rot[:, 2]).tolist(), rot[:, 0].tolist())
        return view, c.computeProjectionMatrixFOV(cam.fov, 1.0, 0.02, 3.0)

    def _image(self) -> bytes:
        return encode_image(self.render())

    def _state(self) -> np.ndarray:
        if self._observed is not None:  # measured before a `try_actions`, no step since
            return self._observed.copy()
        c, r = self.client, self.robot
        js = c.getJointStates(self.arm, list(r.arm_joints))
        pos, orn = c.getLinkState(self.arm, r.ee_link, computeForwardKinematics=True)[4:6]
        fingers = c.getJointStates(self.arm, list(r.finger_joints[:2]))
        opening = abs(fingers[0][0]) + abs(fingers[1][0])
        return np.array([s[0] for s in js] + [s[1] for s in js] + [s[3] for s in js]
                        + list(pos) + list(c.getEulerFromQuaternion(orn)) + [opening], dtype=np.float32)

    def _obj_pos(self, body: int | None = None) -> np.ndarray:
        return np.array(self.client.getBasePositionAndOrientation(self.obj if body is None else body)[0])

    def fingertips(self) -> np.ndarray:
        """Where the fingertips' centre is now (world xyz, m): the ee link's measured pose plus the
        tool offset along its axis."""
        pos, orn = self.client.getLinkState(self.arm, self.robot.ee_link, computeForwardKinematics=True)[4:6]
        rot = np.reshape(self.client.getMatrixFromQuaternion(orn), (3, 3))
        return np.array(pos) + rot[:, 2] * self.robot.tcp_drop

    def task_features(self) -> np.ndarray:
        """What the scene knows of the task at the episode's start and the camera must show: the
        named object's position (m) and turn (sin, cos of its yaw over its symmetry period) and the
        place target (m). The privileged control reads these instead of the frames (sim only)."""
        c = self.client
        pos, orn = c.getBasePositionAndOrientation(self.obj)
        turn = c.getEulerFromQuaternion(orn)[2] * 2 * math.pi / self._symmetry()
        return np.array([*pos, math.sin(turn), math.cos(turn), *self.target_xy], dtype=np.float32)

    def _symmetry(self) -> float:
        # the grasp's symmetry: a bar (kuka) under a half turn, a cube (bridge) under a quarter
        return math.pi if self.scene == "kuka" else math.pi / 2

    def nearer_object(self) -> int:
        """The object nearer the fingertips now (the body id): what a policy that ignores the
        instruction would take."""
        tips = self.fingertips()[:2]
        return min(self.objects, key=lambda b: float(np.linalg.norm(self._obj_pos(b)[:2] - tips)))

    def state(self) -> np.ndarray:
        """The measured robot state (`state_names`), as episodes record it."""
        return self._state()

    def place_error(self) -> float:
        """The object's horizontal distance to the place target now (m)."""
        return float(np.linalg.norm(self._obj_pos()[:2] - self.target_xy))

    # --- acting and scoring: shared by the scripted episodes and closed-loop rollouts -----
    def start_episode(self, rng: np.random.Generator, *, swap: bool = False, take: str = "named") -> ScriptedPolicy:
        """Reset the world to the initial conditions of the episode `rng` seeds and return that
        episode's scripted policy (which holds its per-episode lean and its noise streams).
        Draws exactly what `run_episode` draws before its first step. `swap` (bridge): the same
        world with the other object named. `take`: the object the scripted policy goes for, the
        named one or ("nearer") the one nearer the fingertips, whatever the instruction says."""
        # the wrist's noise and per-episode lean come from a child stream (spawning does not
        # advance `rng`), so the scene and the xyz noise do not depend on how the wrist tilts
        tilt_rng = rng.spawn(1)[0]
        self._build(rng, swap)
        self._start_z = {body: self._obj_pos(body)[2] for body in self.objects}
        body = {"named": self.obj, "nearer": None}[take]
        return ScriptedPolicy(self, rng, tilt_rng, self.nearer_object() if body is None else body)

    def apply_action(self, action) -> float:
        """Play one control step of a raw action [dx, dy, dz, droll, dpitch, dyaw, gripper]: move
        the end-effector targets by it (xyz in m; roll/pitch about the gripper's own axes and yaw
        about the vertical, rad), set the gripper command (1 open, 0 closed; in between drives the
        fingers part way), drive IK there and run the physics for one control period.
        Returns the object's height above its start (m) afterwards."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (len(ACTION_NAMES),) or not np.isfinite(a).all():
            raise ValueError(f"action must be {len(ACTION_NAMES)} finite numbers, got {a!r}")
        self._observed = None
        self.yaw_target += float(a[5])
        self.tilt_target = self.tilt_target + a[3:5]
        self.ee_target = self.ee_target + a[:3]
        self.gripper_cmd = float(a[6])
        self._drive()
        for _ in range(SUBSTEPS):
            self.client.stepSimulation()
        return self.lift()

    def try_actions(self, actions, body: int | None = None) -> float:
        """The most an object (the named one by default) rises while `actions` play from now; then
        the world and the targets are put back as they were (PyBullet's saveState/restoreState),
        so the episode goes on from here as if nothing had been tried."""
        c = self.client
        observed = self._state()  # restoreState leaves the joints' torques of the tried steps: keep what was measured
        saved = c.saveState()
        targets = (self.ee_target.copy(), self.yaw_target, self.tilt_target.copy(), self.gripper_cmd)
        try:
            most = 0.0
            for action in actions:
                lift = self.apply_action(action)
                most = max(most, lift if body is None else self.lift(body))
            return most
        finally:
            c.restoreState(saved)
            c.removeState(saved)
            self.ee_target, self.yaw_target, self.tilt_target, self.gripper_cmd = targets
            self._observed = observed

    def touching(self, body: int) -> bool:
        """Whether the arm (its fingers, in practice) touches `body` now."""
        return bool(self.client.getContactPoints(bodyA=self.arm, bodyB=body))

    def lift(self, body: int | None = None) -> float:
        """An object's height above where it rested at the episode's start (m); the named one's
        by default."""
        body = self.obj if body is None else body
        return float(self._obj_pos(body)[2] - self._start_z[body])

    def outcome(self, lifted_max: float) -> dict:
        """The scene's success rule: the object held more than `LIFT_SUCCESS_M` above its start
        at some step; with the final horizontal distance from the object to the place target."""
        return {"success": bool(lifted_max > LIFT_SUCCESS_M), "lift_m": round(float(lifted_max), 4),
                "place_error_m": round(self.place_error(), 4)}

    # --- the scripted policy -------------------------------------------------------------
    def _plan(self, body: int, rest_z: float | None = None) -> list[tuple[np.ndarray, float, float, int]]:
        """Waypoints (tcp xyz, yaw, gripper, min steps to hold) of a pick-and-place of `body`
        from where it is now; `rest_z`: the height it rests at, where it has been lifted."""
        obj = self._obj_pos(body)
        if rest_z is not None:
            obj[2] = rest_z
        obj_yaw = self.client.getEulerFromQuaternion(self.client.getBasePositionAndOrientation(body)[1])[2]
        period = self._symmetry()  # close the fingers across the object
        yaw = self.yaw_target + _wrap(obj_yaw + self.robot.grasp_yaw - self.yaw_target, period)
        grasp_z = obj[2] - 0.3 * self.obj_half_height
        above = 0.12
        tx, ty = self.target_xy
        place_z = self.surface_z + 2 * self.obj_half_height + 0.04
        return [
            (np.array([obj[0], obj[1], grasp_z + above]), yaw, 1.0, 0),
            (np.array([obj[0], obj[1], grasp_z]), yaw, 1.0, 0),
            (np.array([obj[0], obj[1], grasp_z]), yaw, 0.0, 4),
            (np.array([obj[0], obj[1], grasp_z + above]), yaw, 0.0, 0),
            (np.array([tx, ty, grasp_z + above]), yaw, 0.0, 0),
            (np.array([tx, ty, place_z]), yaw, 0.0, 0),
            (np.array([tx, ty, place_z]), yaw, 1.0, 2),
        ]

    def run_episode(self, rng: np.random.Generator) -> Episode:
        """One scripted episode, recorded: the observation before each action, then the action."""
        script = self.start_episode(rng)
        task = [round(float(v), 6) for v in self.task_features()]
        images, states, actions = [], [], []
        lifted_max = 0.0
        while len(actions) < self.max_steps:
            action = script.next_action()  # computing it leaves the world as it is
            if action is None:
                break
            images.append(self._image())
            states.append(self._state())
            actions.append(action.astype(np.float32))
            lift = self.apply_action(action)
            if script.phase >= 3 and action[6] == GRIPPER_CLOSED:  # lifting, carrying, lowering
                lifted_max = max(lifted_max, lift)
        return Episode(
            images=images,
            state=np.stack(states),
            action=np.stack(actions),
            instruction=KUKA_INSTRUCTION if self.scene == "kuka" else self.instruction,
            source_split="train",
            info={**self.outcome(lifted_max), "completed_plan": script.done, "task": task},
        )

    def run_policy(self, rng: np.random.Generator, policy: Callable | None = None, *,
                   images: bool = True, keep_frames: bool = False) -> Rollout:
        """Closed loop from the initial conditions of the episode `rng` seeds (give it
        `episode_rng(seed, index)` for fetch's episode `index`), for at most `max_steps` steps.

        `policy(rgb, state)` gets the frame as fetch records it (JPEG-encoded and decoded,
        HxWx3 uint8; None when `images` is False, which skips rendering) and the measured state,
        and returns a raw action (7,) for `apply_action`, or None to stop early. `policy=None`
        plays the scripted policy, which stops when its plan is done.
        A step's lift counts toward success while the gripper command is closed (< 0.5).
        `keep_frames` keeps each observed frame and one after the last step."""
        batch = None if policy is None else (lambda which, rgbs, states: [policy(rgbs[0], states[0])])
        return run_lockstep([self], [rng], batch, images=images, keep_frames=[keep_frames])[0]


def _wrap(angle: float, period: float) -> float:
    """The equivalent turn of smallest size, for an object symmetric under `period`."""
    return (angle + period / 2) % period - period / 2
