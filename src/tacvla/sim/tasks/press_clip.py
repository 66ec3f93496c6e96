"""Press clip: a spring clip latches the object; squeeze it past a force threshold, then
pull the object out.

Mechanism: the object carries two spring-loaded tabs on the faces the fingers close on
(slide joints, 2400 N/m, 7 mm travel). The object's vertical lift is held by an equality
lock until both tabs are pressed in 5 mm, i.e. about 12 N of squeeze on each; a light grip
holds the object but does not release the clip. Releasing the squeeze while the object is
still seated latches it again.
Initial state: clip at a random place. Success: object in the bowl, released.
Demonstrator: grasps lightly, then squeezes harder step by step until the clip gives (read from
the tabs), and pulls.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import mujoco

from tacvla.sim.demonstrator import Demonstrator, Goal
from tacvla.sim.tasks.base import LIFT_JOINT, CarrierJoint, Task
from tacvla.task_facts import PRESS_CLIP, TaskFacts

TAB_STIFFNESS = 2400.0  # N/m
TAB_TRAVEL = 0.007
UNLATCH_TRAVEL = 0.005
TAB_HALF = (0.012, 0.0035, 0.012)
TABS = ("tab_pos", "tab_neg")


class PressClipDemonstrator(Demonstrator):
    grip_strength = 0.45

    def extract(self, obs: dict) -> Goal | None:
        if self.task.released(self.env.data):
            return None
        obj = self.task.object_pos(self.env.data)
        if (
            not self.task.pressed(self.env.data)
            and self.task.joint_pos(self.env.data, LIFT_JOINT) < 0.002
        ):
            self.grip = min(1.0, self.grip + 0.1)  # squeeze harder until the clip gives
            return Goal(obj, self.grip, self.yaw, noisy=False)
        return super().extract(obs)  # unlocked: pull it off


@dataclass
class PressClip(Task):
    facts: ClassVar[TaskFacts] = PRESS_CLIP
    demonstrator: ClassVar[type[Demonstrator]] = PressClipDemonstrator
    max_steps: int = 120
    object_rgba: tuple[float, float, float, float] = (0.75, 0.2, 0.55, 1.0)

    def mechanism(self) -> list[CarrierJoint]:
        return [CarrierJoint(LIFT_JOINT, "slide", (0, 0, 1), (0.0, 0.06), 2.0, 2.0, locked=True)]

    def build_mount(self, mount: mujoco.MjsBody) -> None:
        mount.add_geom(
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.03, 0.035, 0.008],
            pos=[0, 0, -0.042],
            rgba=[0.3, 0.3, 0.3, 1],
            contype=0,
            conaffinity=0,
        )

    def build_object(self, spec: mujoco.MjSpec) -> mujoco.MjsBody:
        body = super().build_object(spec)
        half_y = self.object_half[1]
        for name, sign in zip(TABS, (1.0, -1.0), strict=True):
            tab = body.add_body(name=name, pos=[0, sign * (half_y + TAB_HALF[1]), 0])
            tab.add_joint(
                name=name,
                type=mujoco.mjtJoint.mjJNT_SLIDE,
                axis=[0, -sign, 0],
                range=[0.0, TAB_TRAVEL],
                stiffness=TAB_STIFFNESS,
                damping=20.0,
            )
            # starts TAB_TRAVEL proud of the face and is pushed flush by the finger
            tab.add_geom(
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=TAB_HALF,
                pos=[0, sign * TAB_TRAVEL, 0],
                rgba=[0.95, 0.8, 0.2, 1],
                mass=0.01,
                friction=[1.0, 0.02, 0.001],
                condim=4,
            )
        return body

    def bind(self, model: mujoco.MjModel) -> None:
        super().bind(model)
        for name in TABS:
            self.ids[f"{name}_qpos"] = model.joint(name).qposadr[0]

    def pressed(self, data: mujoco.MjData) -> bool:
        return all(self.joint_pos(data, name) > UNLATCH_TRAVEL for name in TABS)

    def unlocked(self, data: mujoco.MjData) -> bool:
        return self.pressed(data)
