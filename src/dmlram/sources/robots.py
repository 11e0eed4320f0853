"""The robots of the sim scenes (dmlram.sources.scene): their URDFs, joints and limits, the
control and physics rates, the action's and the state's names, and a quiet headless PyBullet
connection."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pybullet as pb
import pybullet_data
from pybullet_utils.bullet_client import BulletClient

CONTROL_HZ = 10
PHYSICS_HZ = 240
SUBSTEPS = PHYSICS_HZ // CONTROL_HZ
MAX_STEP_YAW = 0.15  # rad per control step
MAX_STEP_TILT = 0.06  # rad per control step, for each of roll and pitch
TILT_MAX = 0.25  # rad: the typical most the wrist leans from top-down while moving (14 degrees)
ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
LIFT_SUCCESS_M = 0.05  # an episode succeeds when the held object rose more than this above its start
GRIPPER_OPEN, GRIPPER_CLOSED = 1.0, 0.0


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


def panda_urdf() -> str:
    """pybullet_data's panda.urdf drawn with its collision meshes (see the module docstring), in a
    folder of this user's under the temp dir, named by its content; a file there that does not
    hold exactly that content (another version, a half-written or planted file) is rewritten."""
    import hashlib
    import os
    import tempfile

    from dmlram.core.userdir import user_folder

    folder = os.path.join(pybullet_data.getDataPath(), "franka_panda")
    with open(os.path.join(folder, "panda.urdf")) as f:
        text = f.read()
    text = (text.replace("package://meshes/visual/", "package://meshes/collision/")
            .replace("package://meshes/", folder + "/meshes/"))
    mine = user_folder()
    path = os.path.join(mine, f"panda-{hashlib.sha256(text.encode()).hexdigest()[:12]}.urdf")
    try:
        with open(path) as f:
            if f.read() == text:
                return path
    except OSError:
        pass
    fd, tmp = tempfile.mkstemp(dir=mine, suffix=".urdf")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)  # atomic: processes building worlds at once each see a whole file
    return path


def _connect_quietly() -> BulletClient:
    """A DIRECT (headless) PyBullet connection. pybullet's C library prints `argv[0]=` to the
    process's standard output on every connection (a rollout makes hundreds): its file descriptor
    points at /dev/null while it connects."""
    import os
    import sys

    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
        return BulletClient(connection_mode=pb.DIRECT)
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def state_names(robot: Robot) -> list[str]:
    joints = [f"j{i}" for i in range(len(robot.arm_joints))]
    return (
        [f"{j}_pos" for j in joints]
        + [f"{j}_vel" for j in joints]
        + [f"{j}_effort" for j in joints]
        + ["ee_x", "ee_y", "ee_z", "ee_roll", "ee_pitch", "ee_yaw", "gripper_opening"]
    )


