"""The sim scenes' cameras as data (`data.<D>.camera`), which dmlram.sources.scene places and
params checks (no pybullet here): a pose range (`CameraRange`, the per-episode distribution of a
camera's pose), a camera on the hand (`WristCamera`), or None (the scene's fixed camera).

A pose is drawn after the objects and the place target, with the same draws whichever camera, so
an episode's layout does not depend on it. kuka: one fixed camera, like the Kuka/QT-Opt data.
bridge: `moving`, BridgeData's many viewpoints (the default); `close`, the same kinds of variation
over smaller ranges, nearer and higher, so that each 5 cm object covers about twice the pixels and
the table's depth is less foreshortened (bench/results/camera-probe-amd-epyc.json: what the
spatial head then locates); `wrist`, a camera on the hand looking down past the fingers
(eye-in-hand, as robomimic's and many real arms' wrist cameras), so that where an object is in
the frame is where it is from the gripper, whatever the episode. A wrist camera makes the draws the
`moving` one does and leaves them unused: the layout, the scripted policy's noise and so every
episode's actions are the same whichever camera."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class CameraRange:
    """Looking at (centre_x +- jitter, +- jitter) on the table from `distance` m, yaw 90 +- `yaw`
    degrees (90: from the far side of the table, facing the arm), pitch in `pitch` degrees."""

    centre_x: float
    jitter: float
    distance: tuple[float, float]
    yaw: float
    pitch: tuple[float, float]


@dataclasses.dataclass(frozen=True)
class WristCamera:
    """On the hand: `back` m behind and `up` m above the gripper's tool point in the hand's own
    frame, looking along the gripper's axis (down when the gripper is level), `fov` degrees; the
    image's top is the hand's x axis, so the frame turns with the gripper's yaw."""

    back: float
    up: float
    fov: float


MOVING = CameraRange(0.45, 0.05, (0.9, 1.2), 30.0, (-60.0, -35.0))
CAMERAS = {"kuka": {"fixed": None},
           "bridge": {"moving": MOVING,
                      "close": CameraRange(0.48, 0.03, (0.6, 0.75), 20.0, (-75.0, -55.0)),
                      "wrist": WristCamera(0.05, 0.08, 70.0)}}


def camera_of(scene: str, camera: str | None) -> str:
    """The camera's name (None: the scene's first, its default); an unknown one is one clear error."""
    cameras = CAMERAS[scene]
    if camera is None:
        return next(iter(cameras))
    if camera not in cameras:
        raise ValueError(f"camera={camera}: the {scene} scene has no such camera; it has {', '.join(cameras)}")
    return camera
