"""Slide pull: the object must slide inward along a rail to unlock, then be pulled out.

Mechanism: a horizontal slide toward the robot (4 cm, with friction) below a vertical lift.
The lift is held by an equality lock until the object has slid 3.5 cm inward; sliding back
out while still seated locks it again.
Initial state: rail at a random place. Success: object in the bowl, released.
Demonstrator: grasps, pushes the object along the rail to its end, then pulls up.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import mujoco
import numpy as np

from tacvla.sim.demonstrator import Demonstrator, Goal
from tacvla.sim.tasks.base import LIFT_JOINT, CarrierJoint, Task
from tacvla.task_facts import SLIDE_PULL, TaskFacts

SLIDE_JOINT = "slide"
SLIDE_TRAVEL = 0.04
UNLOCK_TRAVEL = 0.035
INWARD = np.array([-1.0, 0.0, 0.0])  # toward the robot base


class SlidePullDemonstrator(Demonstrator):
    def extract(self, obs: dict) -> Goal | None:
        if self.task.released(self.env.data):
            return None
        obj = self.task.object_pos(self.env.data)
        if self.task.joint_pos(self.env.data, SLIDE_JOINT) < UNLOCK_TRAVEL + 0.002:
            return Goal(obj + 0.02 * INWARD, self.grip, self.yaw, noisy=False)
        return super().extract(obs)  # unlocked: pull it off


@dataclass
class SlidePull(Task):
    facts: ClassVar[TaskFacts] = SLIDE_PULL
    demonstrator: ClassVar[type[Demonstrator]] = SlidePullDemonstrator
    max_steps: int = 120
    object_rgba: tuple[float, float, float, float] = (0.2, 0.7, 0.35, 1.0)

    def mechanism(self) -> list[CarrierJoint]:
        return [
            CarrierJoint(SLIDE_JOINT, "slide", tuple(INWARD), (0.0, SLIDE_TRAVEL), 4.0, 5.0),
            CarrierJoint(LIFT_JOINT, "slide", (0, 0, 1), (0.0, 0.06), 2.0, 2.0, locked=True),
        ]

    def build_mount(self, mount: mujoco.MjsBody) -> None:
        box = mujoco.mjtGeom.mjGEOM_BOX
        mount.add_geom(
            type=box,
            size=[0.05, 0.008, 0.004],
            pos=[-SLIDE_TRAVEL / 2, 0, -0.034],
            rgba=[0.55, 0.55, 0.6, 1],
            contype=0,
            conaffinity=0,
        )
        mount.add_geom(
            type=box,
            size=[0.004, 0.03, 0.01],
            pos=[-SLIDE_TRAVEL - 0.03, 0, -0.03],
            rgba=[0.8, 0.1, 0.1, 1],
            contype=0,
            conaffinity=0,
        )

    def unlocked(self, data: mujoco.MjData) -> bool:
        return self.joint_pos(data, SLIDE_JOINT) >= UNLOCK_TRAVEL
