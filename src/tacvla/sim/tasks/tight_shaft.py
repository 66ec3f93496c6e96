"""Tight shaft: the object sits on a vertical shaft with a tight, high-friction fit.

Mechanism: a vertical slide joint (the shaft) with a large frictionloss (30 N) carries the
object; the object comes off when it has been pulled up the whole shaft (6 cm). Holding
friction is 2 * mu * grip force, so a weak grip (command below ~0.8) slips on the pad while
a full grip (~23 N per finger) pulls it off.
Initial state: shaft at a random place on the table. Success: object in the bowl, released.
Demonstrator: grasps with a random grip strength; when the object slips (the hand rises but the
object stays), it re-grasps with a full grip and pulls again.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import mujoco

from tacvla.sim.demonstrator import Demonstrator, Goal
from tacvla.sim.tasks.base import LIFT_JOINT, CarrierJoint, Task
from tacvla.task_facts import TIGHT_SHAFT, TaskFacts

SHAFT_FRICTION = 30.0  # N
SLIP_GAP = 0.012  # m of hand-over-object rise that counts as a slip


class TightShaftDemonstrator(Demonstrator):
    def reset_task(self) -> None:
        # how hard a person first grips varies; below ~0.8 the fit wins and the object slips
        self.grip = float(self.rng.uniform(0.55, 1.0))

    def extract(self, obs: dict) -> Goal | None:
        if self.task.released(self.env.data):
            return None
        obj, ee = self.task.object_pos(self.env.data), self.env.ee_pos()
        if ee[2] - obj[2] > SLIP_GAP:  # slipping: open, re-grasp harder
            self.grip = 1.0
            self._go("descend")
            return Goal(ee, 0.0, self.yaw, noisy=False)
        return super().extract(obs)  # holding: keep pulling up the shaft


@dataclass
class TightShaft(Task):
    facts: ClassVar[TaskFacts] = TIGHT_SHAFT
    demonstrator: ClassVar[type[Demonstrator]] = TightShaftDemonstrator
    max_steps: int = 100

    def mechanism(self) -> list[CarrierJoint]:
        return [CarrierJoint(LIFT_JOINT, "slide", (0, 0, 1), (0.0, 0.06), SHAFT_FRICTION, 5.0)]

    def build_mount(self, mount: mujoco.MjsBody) -> None:
        mount.add_geom(
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[0.006, 0.05],
            pos=[0, 0, 0.0],
            rgba=[0.6, 0.6, 0.6, 1],
            contype=0,
            conaffinity=0,
        )
        mount.add_geom(
            type=mujoco.mjtGeom.mjGEOM_CYLINDER,
            size=[0.035, 0.0045],
            pos=[0, 0, -0.045],
            rgba=[0.3, 0.3, 0.3, 1],
            contype=0,
            conaffinity=0,
        )
