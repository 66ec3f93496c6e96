"""Cartesian control of the Panda: damped-least-squares IK onto the joint position servos.

The policy acts at 10 Hz with end-effector deltas; between two policy steps this controller
runs at physics rate (every `ik_every` physics steps) and turns the current target pose of
the grasp site into joint position targets for the arm's position actuators. A nullspace
term pulls the arm toward a home posture so the redundant seventh degree of freedom never
drifts.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from tacvla.sim import scene

FINGER_OPEN = 0.04  # finger joint range is [0, 0.04] m each (gripper opening = 2 x joint)

# Gripper pointing down, fingers closing along world y: site axes (x, y, z) in world.
DOWN_ROTATION = np.diag([1.0, -1.0, -1.0])
# A posture with the gripper pointing down, the starting guess for the home IK.
READY_Q = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 0.0, 0.0])


@dataclass(frozen=True)
class ControllerConfig:
    damping: float = 0.05  # DLS damping lambda (m / rad)
    nullspace_gain: float = 0.3
    step_gain: float = 1.6  # joint target = q + gain * dq; > 1 offsets the servo lag
    max_joint_step: float = 0.08  # rad per IK update
    ik_every: int = 5  # physics steps between IK updates


def rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Axis-angle (3,) that rotates `current` (3, 3) onto `target` (3, 3), world frame."""
    q_target, q_current = np.empty(4), np.empty(4)
    mujoco.mju_mat2Quat(q_target, target.reshape(9))
    mujoco.mju_mat2Quat(q_current, current.reshape(9))
    err = np.empty(3)
    mujoco.mju_subQuat(err, q_target, q_current)  # in the current frame
    return current.reshape(3, 3) @ err


class CartesianController:
    """Tracks a target pose of the grasp site with the 7 arm joints, and sets the gripper."""

    def __init__(self, model: mujoco.MjModel, config: ControllerConfig = ControllerConfig()):
        self.model, self.config = model, config
        self.site_id = model.site(scene.GRASP_SITE).id
        self.arm_qpos = np.array([model.joint(j).qposadr[0] for j in scene.ARM_JOINTS])
        self.arm_dof = np.array([model.joint(j).dofadr[0] for j in scene.ARM_JOINTS])
        self.finger_qpos = np.array([model.joint(j).qposadr[0] for j in scene.FINGER_JOINTS])
        self.arm_act = np.arange(7)
        self.finger_act = np.array([7, 8])
        self.lower = model.jnt_range[[model.joint(j).id for j in scene.ARM_JOINTS], 0]
        self.upper = model.jnt_range[[model.joint(j).id for j in scene.ARM_JOINTS], 1]
        self.home_q = np.zeros(7)
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def _dq(self, data: mujoco.MjData, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """Joint step (7,) toward the target pose, with the home posture in the nullspace."""
        mujoco.mj_jacSite(self.model, data, self._jacp, self._jacr, self.site_id)
        jac = np.vstack([self._jacp[:, self.arm_dof], self._jacr[:, self.arm_dof]])  # (6, 7)
        err = np.concatenate(
            [pos - data.site_xpos[self.site_id], rotation_error(rot, data.site_xmat[self.site_id])]
        )
        lam2 = self.config.damping**2
        jjt = jac @ jac.T + lam2 * np.eye(6)
        dq = jac.T @ np.linalg.solve(jjt, err)
        pinv = jac.T @ np.linalg.solve(jjt, np.eye(6))
        q = data.qpos[self.arm_qpos]
        dq += (np.eye(7) - pinv @ jac) @ (self.config.nullspace_gain * (self.home_q - q))
        return dq

    def solve_home(self, data: mujoco.MjData, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """Kinematic IK (no dynamics) from the current qpos: the joint posture (7,) reaching
        `pos`, `rot`. Used once per reset to place the arm; the result is also the nullspace
        home for the rest of the episode."""
        self.home_q = data.qpos[self.arm_qpos].copy()
        for _ in range(200):
            mujoco.mj_kinematics(self.model, data)
            mujoco.mj_comPos(self.model, data)  # the Jacobian needs cdof
            q = data.qpos[self.arm_qpos]
            # half steps, clipped: full Gauss-Newton steps can oscillate far from the target
            dq = np.clip(0.5 * self._dq(data, pos, rot), -0.1, 0.1)
            data.qpos[self.arm_qpos] = np.clip(q + dq, self.lower, self.upper)
            self.home_q = data.qpos[self.arm_qpos].copy()
        mujoco.mj_kinematics(self.model, data)
        return self.home_q.copy()

    def apply(self, data: mujoco.MjData, pos: np.ndarray, rot: np.ndarray, grip: float) -> None:
        """Set actuator targets for one IK update. `grip` in [0, 1], 1 = fully closed."""
        dq = np.clip(
            self._dq(data, pos, rot), -self.config.max_joint_step, self.config.max_joint_step
        )
        q = data.qpos[self.arm_qpos]
        data.ctrl[self.arm_act] = np.clip(q + self.config.step_gain * dq, self.lower, self.upper)
        data.ctrl[self.finger_act] = FINGER_OPEN * (1.0 - grip)

    def gripper_width(self, data: mujoco.MjData) -> float:
        """Opening between the finger pads (m)."""
        return float(np.sum(data.qpos[self.finger_qpos]))
