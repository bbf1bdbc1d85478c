"""What a person playing the focal avatar uses: the keys and the first-person eye.

The desktop window (`viewing.play`) and the browser study (`study/`) share them:
`KEYMAP` and `keys_to_action` turn held keys into the paper's discretised action (-1, 0
or +1 per dimension; both keys of a pair cancel), and `eye_camera` / `focal_pitch` place
the first-person camera both draw (the study page is sent its pose).
"""

from __future__ import annotations

import math
from typing import Iterable

import mujoco
import numpy as np

# action index -> (keys for +1, keys for -1)
KEYMAP: dict[int, tuple[tuple[str, ...], tuple[str, ...]]] = {
    0: (("w",), ("s",)),                      # forward / back
    1: (("a",), ("d",)),                      # strafe left / right
    2: (("left",), ("right",)),               # turn left (counter-clockwise) / right
    3: (("up",), ("down",)),                  # look up / down
    4: (("space",), ("c", "left_control", "right_control")),  # jump / crouch
}
QUIT_KEYS = ("escape",)
HELP = ("W/S move  A/D strafe  arrows turn and look  Space jump  C/Ctrl crouch  Esc quit")
_EYE_AHEAD = 0.3  # metres


def keys_to_action(keys: Iterable[str]) -> np.ndarray:
    """The (5,) action in {-1, 0, +1} for a set of pressed key names (lower case)."""
    pressed = {k.lower() for k in keys}
    action = np.zeros(5)
    for index, (plus, minus) in KEYMAP.items():
        action[index] = float(any(k in pressed for k in plus)) - float(
            any(k in pressed for k in minus))
    return action


def eye_camera(model, data, name: str, pitch: float, camera: mujoco.MjvCamera | None = None):
    """A free camera at model camera `name`'s position, looking along its body's heading,
    tilted up by `pitch` radians (the avatar's look angle). The eye sits 0.3 m ahead of
    the camera, so that the near clipping plane cuts away the avatar's own sphere and
    nose, which would otherwise fill the view."""
    if camera is None:
        camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    forward = data.xmat[model.cam_bodyid[cam_id]].reshape(3, 3)[:, 0]
    yaw = math.atan2(forward[1], forward[0])
    eye = data.cam_xpos[cam_id] + _EYE_AHEAD * np.array([math.cos(yaw), math.sin(yaw), 0.0])
    camera.distance = 0.05
    camera.azimuth = math.degrees(yaw)
    camera.elevation = math.degrees(pitch)
    direction = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw),
                          math.sin(pitch)])
    camera.lookat[:] = eye + camera.distance * direction
    return camera


def focal_pitch(env) -> float:
    """The focal avatar's look angle (radians), 0 when the task does not expose it."""
    avatars = getattr(env.task, "avatars", None)  # GoalCycleTask's avatar entities
    try:
        return float(avatars[0].state.pitch)
    except (TypeError, IndexError, AttributeError):
        return 0.0
