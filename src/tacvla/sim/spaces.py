"""The action and state vectors of the simulated robot: sizes, ranges and names.

Action (7,): [0:3] end-effector delta position (world frame, m per step, each component
clipped to +-MAX_DELTA_POS), [3:6] delta rotation (world-frame axis-angle, rad per step,
clipped to +-MAX_DELTA_ROT), [6] gripper command in [0, 1] with 1 = fully closed.
State (17,): end-effector position (3), orientation as the first two columns of its rotation
matrix (6, continuous unlike Euler angles), gripper opening in m (1), arm joints in rad (7).
"""

from __future__ import annotations

import numpy as np

ACTION_DIM = 7
MAX_DELTA_POS = 0.03
MAX_DELTA_ROT = 0.2
ACTION_LOW = np.array([-MAX_DELTA_POS] * 3 + [-MAX_DELTA_ROT] * 3 + [0.0], dtype=np.float32)
ACTION_HIGH = np.array([MAX_DELTA_POS] * 3 + [MAX_DELTA_ROT] * 3 + [1.0], dtype=np.float32)
ACTION_NAMES = ("dx", "dy", "dz", "drx", "dry", "drz", "gripper")
STATE_NAMES = (
    "ee_x",
    "ee_y",
    "ee_z",
    *(f"ee_rot6d_{i}" for i in range(6)),  # first two columns of the rotation matrix
    "gripper_width",
    *(f"joint{i}" for i in range(1, 8)),
)
STATE_DIM = len(STATE_NAMES)
# Privileged, for recording and diagnosis only: the object's position and 6-D rotation.
ENVIRONMENT_STATE_NAMES = ("obj_x", "obj_y", "obj_z", *(f"obj_rot6d_{i}" for i in range(6)))
ENVIRONMENT_STATE_DIM = len(ENVIRONMENT_STATE_NAMES)


def rotation_6d(matrix: np.ndarray) -> np.ndarray:
    """The first two columns of a (3, 3) rotation, flattened (6,): continuous, unlike Euler."""
    return matrix[:, :2].T.reshape(6)
