"""Scripted demonstrators (the paper's "scripted experts"; not the model's action expert,
`tacvla.model.expert`): a phase machine that reads privileged simulator state.

Every task runs the same skeleton (approach, descend, grasp, extract, lift, transport,
lower, release, retreat); a task's expert overrides `extract` (its mechanism) and may
override `locate` (where it believes the object is). Experts act through the same 7-D action
as a policy, add small motion noise, and recover: when the object leaves the hand during
transport they go back and grasp it again. Where touch matters on the real task the expert's
decisions depend on contact (grip harder on a slip, press until the clip gives, explore
until touch), so demonstrations carry the tactile signal the policy must learn to use.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from tacvla.sim import scene
from tacvla.sim.controller import DOWN_ROTATION, rotation_error
from tacvla.sim.spaces import ACTION_HIGH, ACTION_LOW

if TYPE_CHECKING:
    from tacvla.sim.env import TacVLAEnv

CARRY_HEIGHT = 0.2
APPROACH_HEIGHT = 0.09
POS_TOLERANCE = 0.008
RELEASE_HEIGHT = 0.055


def yaw_rotation(yaw: float) -> np.ndarray:
    """The downward gripper turned by `yaw` rad about the world z axis: (3, 3)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ DOWN_ROTATION


@dataclass
class Goal:
    pos: np.ndarray  # (3,) grasp-site target, world frame
    grip: float  # gripper command in [0, 1]
    yaw: float = 0.0  # gripper yaw about world z
    noisy: bool = True  # add motion noise (free-space motion only)


class Demonstrator:
    """Base demonstrator. `reset(seed)` once per episode after `env.reset`, `act(obs)` per
    step."""

    grip_strength = 1.0  # command used to hold the object
    noise_std = 0.002  # m per step of motion noise in free space
    grasp_steps = 6

    def __init__(self, env):
        self.env: TacVLAEnv = env.unwrapped
        self.task = self.env.task
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)
        self.phase, self.timer, self.yaw = "approach", 0, 0.0
        # Whether the last action was a free-space move, the only kind the expert adds its
        # own motion noise to (`tacvla collect --perturb-std` perturbs only those).
        self.free_motion = True
        # Whether it was the descent onto the object or the grasp (`tacvla collect
        # --grasp-perturb-std` perturbs those).
        self.closing_in = False
        self.grip = self.grip_strength
        self.reset_task()

    def reset_task(self) -> None:
        """Per-episode expert state of a task (none by default)."""

    # ----- what the expert believes -----------------------------------------------------
    def locate(self) -> np.ndarray:
        """Where to grasp (3,): the object's centre, read from the simulator."""
        return self.task.object_pos(self.env.data)

    def extract(self, obs: dict) -> Goal | None:
        """The mechanism phase, run while holding the object; None once it is free. The
        base pulls straight up, which is what every mechanism needs once unlocked."""
        if self.task.released(self.env.data):
            return None
        ee, obj = self.env.ee_pos(), self.task.object_pos(self.env.data)
        return Goal(np.array([ee[0], ee[1], obj[2] + 0.03]), self.grip, self.yaw, noisy=False)

    # ----- phase machine ----------------------------------------------------------------
    def _reached(self, pos: np.ndarray, tolerance: float = POS_TOLERANCE) -> bool:
        return float(np.linalg.norm(self.env.ee_pos() - pos)) < tolerance

    def _go(self, phase: str) -> None:
        self.phase, self.timer = phase, 0

    def plan(self, obs: dict) -> Goal:
        """The goal for this step, advancing phases as they complete."""
        self.timer += 1
        held = self.env.object_in_hand()
        if self.phase in ("lift", "transport", "lower") and not held:
            self.on_drop()
        if self.phase == "approach":
            goal = Goal(self.locate() + np.array([0, 0, APPROACH_HEIGHT]), 0.0, self.yaw)
            if self._reached(goal.pos, 0.015):
                self._go("descend")
            return goal
        if self.phase == "descend":
            goal = Goal(self.locate(), 0.0, self.yaw, noisy=False)
            if self._reached(goal.pos) or self.timer > 12:
                self._go("grasp")
            return goal
        if self.phase == "grasp":
            if self.timer >= self.grasp_steps:
                self._go("extract")
            return Goal(self.locate(), self.grip, self.yaw, noisy=False)
        if self.phase == "extract":
            extracting = self.extract(obs)
            if extracting is not None:
                return extracting
            self._go("lift")
        ee = self.env.ee_pos()
        if self.phase == "lift":
            goal = Goal(np.array([ee[0], ee[1], CARRY_HEIGHT]), self.grip, self.yaw)
            if ee[2] > CARRY_HEIGHT - 0.02:
                self._go("transport")
            return goal
        bowl = scene.BOWL_CENTER
        if self.phase == "transport":
            goal = Goal(np.array([bowl[0], bowl[1], CARRY_HEIGHT]), self.grip, 0.0)
            if self._reached(goal.pos, 0.015):
                self._go("lower")
            return goal
        if self.phase == "lower":
            goal = Goal(np.array([bowl[0], bowl[1], RELEASE_HEIGHT]), self.grip, 0.0, noisy=False)
            if self._reached(goal.pos, 0.012) or self.timer > 10:
                self._go("release")
            return goal
        if self.phase == "release":
            if self.timer >= 5:
                self._go("retreat")
            return Goal(ee, 0.0, 0.0, noisy=False)
        return Goal(np.array([bowl[0], bowl[1], CARRY_HEIGHT]), 0.0, 0.0)

    def on_drop(self) -> None:
        """The object left the hand while carrying it: go back and grasp it again."""
        self._go("approach")

    def act(self, obs: dict) -> np.ndarray:
        """The next action (7,) float32."""
        self.closing_in = self.phase in ("descend", "grasp")  # plan() may move the phase on
        goal = self.plan(obs)
        self.free_motion = goal.noisy
        dpos = goal.pos - self.env.step_origin  # the target's, or the hand's position
        if goal.noisy:
            dpos = dpos + self.noise_std * self.rng.standard_normal(3)
        drot = rotation_error(yaw_rotation(goal.yaw), self.env.target_rot)
        action = np.concatenate([dpos, drot, [goal.grip]])
        return np.clip(action, ACTION_LOW, ACTION_HIGH).astype(np.float32)
