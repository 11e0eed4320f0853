"""PyBullet scenes that stand in for the paper's two datasets, driven by a scripted noisy policy.

- `kuka`: a KUKA iiwa with its two-finger gripper (pybullet_data `kuka_with_gripper2.sdf`, as in
  pybullet's KukaGymEnv) picks a block out of a tray and drops it at another spot in the tray,
  from a fixed camera, like the Kuka/QT-Opt data.
- `bridge`: a Franka Panda does tabletop pick-and-place; object colour, size and pose, the
  place target and the camera pose vary per episode, like BridgeData's many scenes.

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
"""

from __future__ import annotations

import math
import multiprocessing
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pybullet as pb
import pybullet_data
from pybullet_utils.bullet_client import BulletClient

from ..contract import Episode, encode_image

CONTROL_HZ = 10
PHYSICS_HZ = 240
SUBSTEPS = PHYSICS_HZ // CONTROL_HZ
MAX_STEP_YAW = 0.15  # rad per control step
MAX_STEP_TILT = 0.06  # rad per control step, for each of roll and pitch
TILT_MAX = 0.25  # rad: the typical most the wrist leans from top-down while moving (14 degrees)
ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]


@dataclass(frozen=True)
class Robot:
    """How one arm is loaded and driven."""

    name: str
    arm_joints: tuple[int, ...]
    ee_link: int  # link whose pose IK controls and the state reports
    finger_joints: tuple[int, ...]
    finger_open: tuple[float, ...]
    finger_closed: tuple[float, ...]
    finger_force: float
    arm_force: float
    home_joints: tuple[float, ...]
    tcp_drop: float  # ee link height above the fingertips' centre, pointing down
    grasp_yaw: float  # gripper yaw, relative to the object's, that closes across its y axis
    max_step_xyz: float  # m per control step the policy may command (the iiwa grasp fails faster)


KUKA = Robot(
    name="kuka_iiwa",
    arm_joints=tuple(range(7)),
    ee_link=6,
    finger_joints=(8, 11, 10, 13),
    finger_open=(-0.3, 0.3, 0.0, 0.0),
    finger_closed=(0.0, 0.0, 0.0, 0.0),
    finger_force=12.0,
    arm_force=200.0,
    home_joints=(0.006418, 0.413184, -0.011401, -1.589317, 0.005379, 1.137684, -0.006539),
    tcp_drop=0.255,
    grasp_yaw=math.pi / 2,
    max_step_xyz=0.03,
)
PANDA = Robot(
    name="franka_panda",
    arm_joints=tuple(range(7)),
    ee_link=11,
    finger_joints=(9, 10),
    finger_open=(0.04, 0.04),
    finger_closed=(0.0, 0.0),
    finger_force=40.0,
    arm_force=240.0,
    home_joints=(0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785),
    tcp_drop=0.0,
    grasp_yaw=0.0,
    max_step_xyz=0.04,
)


def state_names(robot: Robot) -> list[str]:
    joints = [f"j{i}" for i in range(len(robot.arm_joints))]
    return (
        [f"{j}_pos" for j in joints]
        + [f"{j}_vel" for j in joints]
        + [f"{j}_effort" for j in joints]
        + ["ee_x", "ee_y", "ee_z", "ee_roll", "ee_pitch", "ee_yaw", "gripper_opening"]
    )


class Scene:
    """One PyBullet world; `run_episode` resets it and plays one scripted episode."""

    def __init__(self, scene: str, image_size: int, max_steps: int, action_noise: float):
        self.scene = scene
        self.robot = KUKA if scene == "kuka" else PANDA
        self.image_size = image_size
        self.max_steps = max_steps
        self.noise = action_noise
        self.client = BulletClient(connection_mode=pb.DIRECT)
        self.client.setAdditionalSearchPath(pybullet_data.getDataPath())

    def close(self) -> None:
        self.client.disconnect()

    # --- world -----------------------------------------------------------------------------
    def _build(self, rng: np.random.Generator) -> None:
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
        else:
            self.arm = c.loadURDF("franka_panda/panda.urdf", [0.0, 0.0, self.table_z], useFixedBase=True)
            self.surface_z = self.table_z
            size = float(rng.uniform(0.8, 1.1))
            xy = np.array([0.5, 0.0]) + rng.uniform([-0.08, -0.15], [0.08, 0.15])
            self.obj = c.loadURDF("cube_small.urdf", [xy[0], xy[1], self.surface_z + 0.03 * size],
                                  c.getQuaternionFromEuler([0, 0, rng.uniform(-math.pi / 2, math.pi / 2)]),
                                  globalScaling=size)
            c.changeVisualShape(self.obj, -1, rgbaColor=[*rng.uniform(0.1, 1.0, 3), 1.0])
            self.obj_half_height = 0.025 * size
            side = -1.0 if xy[1] > 0 else 1.0  # place on the other side of the table
            target = np.array([0.5, side * 0.18]) + rng.uniform(-0.05, 0.05, 2)
            marker = c.createVisualShape(pb.GEOM_CYLINDER, radius=0.05, length=0.002,
                                         rgbaColor=[*rng.uniform(0.1, 1.0, 3), 1.0])
            c.createMultiBody(0, baseVisualShapeIndex=marker, basePosition=[target[0], target[1], self.surface_z + 0.001])
            self.camera = dict(
                target=[0.45 + rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), self.surface_z],
                distance=float(rng.uniform(0.9, 1.2)), yaw=float(90 + rng.uniform(-30, 30)),
                pitch=float(rng.uniform(-60, -35)),
            )
        for link in (-1, *range(c.getNumJoints(self.obj))):
            c.changeDynamics(self.obj, link, lateralFriction=1.5, spinningFriction=0.01)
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
        self._drive()
        for _ in range(PHYSICS_HZ // 4):  # let objects settle
            c.stepSimulation()

    def _level_orn(self, yaw: float) -> tuple[float, ...]:
        """The top-down gripper orientation at `yaw` (gripper z axis pointing down)."""
        euler = [0, -math.pi, yaw] if self.robot is KUKA else [math.pi, 0, yaw]
        return self.client.getQuaternionFromEuler(euler)

    def _target_orn(self) -> tuple[float, ...]:
        """The level orientation at the yaw target, turned by the tilt target about the gripper's
        own axes: pitch about its y axis, then roll about its (new) x axis."""
        roll, pitch = self.tilt_target
        c = self.client
        return c.multiplyTransforms([0, 0, 0], self._level_orn(self.yaw_target),
                                    [0, 0, 0], c.getQuaternionFromEuler([roll, pitch, 0]))[1]

    def _tip_offset(self) -> np.ndarray:
        """World vector from the ee link to the fingertips' centre at the target orientation."""
        rot = np.reshape(self.client.getMatrixFromQuaternion(self._target_orn()), (3, 3))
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
    def _image(self) -> bytes:
        w = h = self.image_size
        rgba = self.client.getCameraImage(w, h, self.view, self.proj, renderer=pb.ER_TINY_RENDERER,
                                          flags=pb.ER_NO_SEGMENTATION_MASK)[2]
        return encode_image(np.reshape(rgba, (h, w, 4))[:, :, :3])

    def _state(self) -> np.ndarray:
        c, r = self.client, self.robot
        js = c.getJointStates(self.arm, list(r.arm_joints))
        pos, orn = c.getLinkState(self.arm, r.ee_link, computeForwardKinematics=True)[4:6]
        fingers = c.getJointStates(self.arm, list(r.finger_joints[:2]))
        opening = abs(fingers[0][0]) + abs(fingers[1][0])
        return np.array([s[0] for s in js] + [s[1] for s in js] + [s[3] for s in js]
                        + list(pos) + list(c.getEulerFromQuaternion(orn)) + [opening], dtype=np.float32)

    def _obj_pos(self) -> np.ndarray:
        return np.array(self.client.getBasePositionAndOrientation(self.obj)[0])

    # --- the scripted policy -------------------------------------------------------------
    def _plan(self, rng: np.random.Generator) -> list[tuple[np.ndarray, float, float, int]]:
        """Waypoints (tcp xyz, yaw, gripper, min steps to hold) of a pick-and-place."""
        obj = self._obj_pos()
        obj_yaw = self.client.getEulerFromQuaternion(self.client.getBasePositionAndOrientation(self.obj)[1])[2]
        # close the fingers across the object: a bar (kuka) is symmetric under a half turn,
        # a cube (bridge) under a quarter turn
        period = math.pi if self.scene == "kuka" else math.pi / 2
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
        # the wrist's noise and per-episode lean come from a child stream (spawning does not
        # advance `rng`), so the scene and the xyz noise do not depend on how the wrist tilts
        tilt_rng = rng.spawn(1)[0]
        self._build(rng)
        c = self.client
        plan = self._plan(rng)
        most_lean = TILT_MAX * float(tilt_rng.uniform(0.8, 1.2))  # this operator's habit
        images, states, actions = [], [], []
        lifted_max = 0.0
        start_z = self._obj_pos()[2]
        phase, held = 0, 0
        while len(actions) < self.max_steps and phase < len(plan):
            goal, yaw, grip, hold = plan[phase]
            images.append(self._image())
            states.append(self._state())
            step = self.robot.max_step_xyz
            # the wrist's noise stops within 1 cm of a waypoint, so the fingers close and open level
            moving = bool(np.linalg.norm(goal - self.ee_target - self._tip_offset()) > 0.01)
            dyaw = float(np.clip(yaw - self.yaw_target, -MAX_STEP_YAW, MAX_STEP_YAW))
            lean = self._lean(goal, phase, most_lean)
            dtilt = np.clip(lean - self.tilt_target, -MAX_STEP_TILT, MAX_STEP_TILT)
            dtilt = dtilt + tilt_rng.normal(0, self.noise * MAX_STEP_TILT, 2) * moving
            self.yaw_target += dyaw
            self.tilt_target = self.tilt_target + dtilt
            # xyz chases the fingertips' goal at the new orientation, so leaning the wrist
            # does not swing the fingertips off their path
            delta = np.clip(goal - self._tip_offset() - self.ee_target, -step, step)
            delta = delta + rng.normal(0, self.noise * step, 3) * (np.abs(delta) > 1e-3).any()
            action = np.array([*delta, *dtilt, dyaw, grip], dtype=np.float32)
            actions.append(action)
            self.ee_target = self.ee_target + delta
            self.gripper_cmd = grip
            self._drive()
            for _ in range(SUBSTEPS):
                c.stepSimulation()
            if phase >= 3 and grip == 0.0:
                lifted_max = max(lifted_max, self._obj_pos()[2] - start_z)
            reached = (np.linalg.norm(goal - self._tip_offset() - self.ee_target) < 0.01
                       and abs(yaw - self.yaw_target) < 0.02
                       and np.abs(self._lean(goal, phase, most_lean) - self.tilt_target).max() < MAX_STEP_TILT)
            held = held + 1 if reached else 0
            if reached and held > hold:
                phase, held = phase + 1, 0
        place_error = float(np.linalg.norm(self._obj_pos()[:2] - self.target_xy))
        return Episode(
            images=images,
            state=np.stack(states),
            action=np.stack(actions),
            instruction="pick up the block and drop it in the tray" if self.scene == "kuka"
            else "put the cube on the disc",
            source_split="train",
            info={"success": bool(lifted_max > 0.05), "lift_m": round(float(lifted_max), 4),
                  "place_error_m": round(place_error, 4), "completed_plan": phase == len(plan)},
        )


def _wrap(angle: float, period: float) -> float:
    """The equivalent turn of smallest size, for an object symmetric under `period`."""
    return (angle + period / 2) % period - period / 2


def sim_meta(name: str, cfg) -> dict:
    robot = KUKA if cfg.scene == "kuka" else PANDA
    return {
        "dataset": name,
        "source": "sim",
        "scene": cfg.scene,
        "robot": robot.name,
        "state_names": state_names(robot),
        "action_names": ACTION_NAMES,
        "action_units": "m, m, m, rad, rad, rad, gripper command (1 open, 0 closed)",
        "image_shape": [cfg.image_size, cfg.image_size, 3],
        "image_format": "JPEG",
        "control_hz": CONTROL_HZ,
        "seed": cfg.seed,
    }


_worker_scene: Scene | None = None


def _init_worker(scene: str, image_size: int, max_steps: int, action_noise: float) -> None:
    global _worker_scene
    _worker_scene = Scene(scene, image_size, max_steps, action_noise)


def _run_one(args: tuple[int, int, str]) -> Episode:
    seed, index, scene = args
    ep = _worker_scene.run_episode(np.random.default_rng([seed, index]))
    ep.source_id = f"{scene}-{seed}-{index}"
    return ep


def iter_sim_episodes(cfg, workers: int = 1) -> Iterator[Episode]:
    """Episodes in index order. Each depends only on (seed, index), so running them in
    `workers` processes gives the same bytes as running them in one."""
    init = (cfg.scene, cfg.image_size, cfg.max_steps, cfg.action_noise)
    jobs = [(cfg.seed, i, cfg.scene) for i in range(cfg.episodes)]
    if workers <= 1:
        _init_worker(*init)
        try:
            yield from map(_run_one, jobs)
        finally:
            _worker_scene.close()
        return
    ctx = multiprocessing.get_context("spawn")  # fork would copy a live PyBullet client
    with ctx.Pool(workers, initializer=_init_worker, initargs=init) as pool:
        yield from pool.imap(_run_one, jobs)
