"""Shaft rotation: a bayonet lock; twist the object 90 degrees, then pull it off the shaft.

Mechanism: a hinge about the vertical shaft (0 to 90 degrees, with friction) below a
vertical lift slide. The lift is held by an equality lock while the twist is under 85
degrees and the object sits at the bottom of the shaft; past 85 degrees the pin is free
of its slot and the lift unlocks.
Initial state: shaft at a random place. Success: object in the bowl, released.
Demonstrator: grasps firmly, turns the hand a quarter turn, then pulls up.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import mujoco
import numpy as np

from tacvla.sim.demonstrator import Demonstrator, Goal
from tacvla.sim.tasks.base import LIFT_JOINT, CarrierJoint, Task
from tacvla.task_facts import SHAFT_ROTATION, TaskFacts

TWIST_JOINT = "twist"
UNLOCK_ANGLE = np.deg2rad(85.0)
QUARTER_TURN = np.pi / 2


class ShaftRotationDemonstrator(Demonstrator):
    def extract(self, obs: dict) -> Goal | None:
        if self.task.released(self.env.data):
            self.yaw = 0.0
            return None
        obj = self.task.object_pos(self.env.data)
        if self.task.joint_pos(self.env.data, TWIST_JOINT) < UNLOCK_ANGLE + 0.02:
            self.yaw = QUARTER_TURN + 0.1  # turn a little past: the hinge's stop holds it
            return Goal(obj, self.grip, self.yaw, noisy=False)
        return super().extract(obs)  # unlocked: pull it off


@dataclass
class ShaftRotation(Task):
    facts: ClassVar[TaskFacts] = SHAFT_ROTATION
    demonstrator: ClassVar[type[Demonstrator]] = ShaftRotationDemonstrator
    max_steps: int = 120
    object_rgba: tuple[float, float, float, float] = (0.85, 0.6, 0.15, 1.0)

    def mechanism(self) -> list[CarrierJoint]:
        return [
            CarrierJoint(TWIST_JOINT, "hinge", (0, 0, 1), (0.0, QUARTER_TURN), 0.3, 0.2),
            CarrierJoint(LIFT_JOINT, "slide", (0, 0, 1), (0.0, 0.06), 2.0, 2.0, locked=True),
        ]

    def build_mount(self, mount: mujoco.MjsBody) -> None:
        cylinder = mujoco.mjtGeom.mjGEOM_CYLINDER
        grey = [0.6, 0.6, 0.6, 1]
        mount.add_geom(type=cylinder, size=[0.006, 0.05], rgba=grey, contype=0, conaffinity=0)
        mount.add_geom(
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            size=[0.002, 0.01],
            pos=[0, 0, -0.035],
            quat=[0.7071, 0.7071, 0, 0],
            rgba=[0.8, 0.1, 0.1, 1],
            contype=0,
            conaffinity=0,
        )
        mount.add_geom(
            type=cylinder,
            size=[0.035, 0.0045],
            pos=[0, 0, -0.045],
            rgba=[0.3, 0.3, 0.3, 1],
            contype=0,
            conaffinity=0,
        )

    def unlocked(self, data: mujoco.MjData) -> bool:
        return self.joint_pos(data, TWIST_JOINT) >= UNLOCK_ANGLE
