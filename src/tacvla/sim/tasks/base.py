"""What every task shares: the graspable object, the jointed mount that holds it (the
mechanism), the per-episode randomization, and success. (The scripted demonstrators'
shared phase machine lives in `tacvla.sim.demonstrator`.)

A mechanism is a chain of joints fixed on the table ("carrier"), whose last body is welded
to the free object. Each joint may be locked by an equality constraint that the task
releases when a physical condition holds (a twist past 85 degrees, a clip pressed past its
force threshold...). The final joint of every chain is a vertical lift; when it reaches its
top the weld is dropped: the object has come off its mount and is free in the hand.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import mujoco
import numpy as np

from tacvla.sim import scene
from tacvla.task_facts import TaskFacts

if TYPE_CHECKING:
    from tacvla.sim.demonstrator import Demonstrator

OBJECT_BODY = "object"
OBJECT_GEOM = "object_geom"
WELD = "mount_weld"
LIFT_JOINT = "lift"
_EPS = 1e-3
SEATED = 0.002  # m: the lift counts as at the bottom of its travel


@dataclass(frozen=True)
class CarrierJoint:
    """One joint of a mechanism chain, from the table up to the object."""

    name: str
    kind: str  # "slide" or "hinge"
    axis: tuple[float, float, float]
    range: tuple[float, float]
    frictionloss: float = 0.0
    damping: float = 1.0
    locked: bool = False  # starts locked by an equality constraint


@dataclass
class Task:
    """Base of the five tasks. Subclasses set their `facts` (id, label, prompt, kind, from
    `tacvla.task_facts`), their scripted `demonstrator` class and the fields (step limit,
    object), and override what differs: `mechanism()`, `build_mount()`, `update_locks()`,
    and for a free object `place_free_object()` (plus `sample_mount()`, `wrist_view()`,
    `disturb()`)."""

    facts: ClassVar[TaskFacts]
    demonstrator: ClassVar[type[Demonstrator]]
    name: ClassVar[str]  # `facts.id` and `facts.prompt`, on the class as on an instance
    prompt: ClassVar[str]
    max_steps: int = 100
    object_half: tuple[float, float, float] = (0.02, 0.02, 0.03)
    object_rgba: tuple[float, float, float, float] = (0.2, 0.5, 0.85, 1.0)
    supports_disturbance: bool = False  # whether the human-disturbance condition applies
    ids: dict[str, int] = field(default_factory=dict)

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls.name, cls.prompt = cls.facts.id, cls.facts.prompt

    # ----- building -------------------------------------------------------------------
    def mechanism(self) -> list[CarrierJoint]:
        """The joints from the table to the object; the last must be the vertical lift.
        Empty for a task whose object lies free (in-box picking)."""
        return []

    def build(self, spec: mujoco.MjSpec) -> None:
        """Add the mount, the chain and the object to the scene spec."""
        parent = spec.worldbody.add_body(name="mount", pos=[0.5, 0.0, 0.0])
        self.build_mount(parent)
        if not self.mechanism():
            self.build_object(spec)
            return
        for joint in self.mechanism():
            parent = parent.add_body(name=f"carrier_{joint.name}")
            kind = (
                mujoco.mjtJoint.mjJNT_SLIDE
                if joint.kind == "slide"
                else mujoco.mjtJoint.mjJNT_HINGE
            )
            parent.add_joint(
                name=joint.name,
                type=kind,
                axis=joint.axis,
                range=joint.range,
                frictionloss=joint.frictionloss,
                damping=joint.damping,
                armature=0.5,
                # stiff, nearly hard friction: MuJoCo's default soft frictionloss lets a
                # light (carrier-sized) chain creep under any load, so the fit would not hold
                solref_friction=[0.004, 1.0],
                solimp_friction=[0.99, 0.999, 0.001, 0.5, 2.0],
            )
            parent.add_geom(  # tiny massive geom: a chain of massless bodies is singular
                type=mujoco.mjtGeom.mjGEOM_SPHERE,
                size=[0.004],
                mass=0.05,
                contype=0,
                conaffinity=0,
                group=4,
            )
            if joint.locked:
                spec.add_equality(
                    name=f"lock_{joint.name}",
                    type=mujoco.mjtEq.mjEQ_JOINT,
                    name1=joint.name,
                    data=[joint.range[0], 0, 0, 0, 0] + [0] * 7,
                    solref=[0.005, 1.0],  # stiff: a hard pull barely moves a lock
                )
        parent.name = "carrier_tip"
        self.build_object(spec)
        spec.add_equality(
            name=WELD,
            type=mujoco.mjtEq.mjEQ_WELD,
            name1=OBJECT_BODY,
            name2="carrier_tip",
            objtype=mujoco.mjtObj.mjOBJ_BODY,
            data=[0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1, 0],
            solref=[0.01, 1],
        )

    def build_mount(self, mount: mujoco.MjsBody) -> None:
        """Visual parts of the mount (the shaft, the rail...)."""

    def build_object(self, spec: mujoco.MjSpec) -> mujoco.MjsBody:
        body = spec.worldbody.add_body(name=OBJECT_BODY, pos=[0.5, 0, 0.2])
        body.add_freejoint(name="object_free")
        body.add_geom(
            name=OBJECT_GEOM,
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=self.object_half,
            rgba=self.object_rgba,
            mass=0.1,
            friction=[1.0, 0.02, 0.001],
            condim=4,
        )
        return body

    def bind(self, model: mujoco.MjModel) -> None:
        """Cache ids once the scene is compiled."""
        self.ids = {
            "mount": model.body("mount").id,
            "object": model.body(OBJECT_BODY).id,
            "object_geom": model.geom(OBJECT_GEOM).id,
            "object_qpos": model.joint("object_free").qposadr[0],
            "object_dof": model.joint("object_free").dofadr[0],
        }
        obj = self.ids["object"]
        # the object and anything jointed to it (the clip's tabs)
        self.object_geoms = frozenset(
            int(g) for g in range(model.ngeom) if model.body_rootid[model.geom_bodyid[g]] == obj
        )
        if self.mechanism():
            self.ids["weld"] = model.equality(WELD).id
        for joint in self.mechanism():
            self.ids[f"{joint.name}_qpos"] = model.joint(joint.name).qposadr[0]
            if joint.locked:
                self.ids[f"lock_{joint.name}"] = model.equality(f"lock_{joint.name}").id

    # ----- episodes -------------------------------------------------------------------
    def sample_mount(self, rng: np.random.Generator) -> np.ndarray:
        """Mount position on the table (3,), randomized per episode."""
        return np.array([rng.uniform(0.45, 0.58), rng.uniform(-0.14, 0.06), 0.0])

    def mount_height(self) -> float:
        """Height of the object's centre above the mount when seated."""
        return 0.05

    def initialize(self, model: mujoco.MjModel, data: mujoco.MjData, rng) -> None:
        """Place the mount, seat the object on it, engage the weld and the locks."""
        model.body_pos[self.ids["mount"]] = self.sample_mount(rng)
        model.body_pos[self.ids["mount"]][2] = self.mount_height()
        if not self.mechanism():
            self.place_free_object(model, data, rng)
            return
        data.eq_active[self.ids["weld"]] = True
        for joint in self.mechanism():
            data.qpos[self.ids[f"{joint.name}_qpos"]] = joint.range[0]
            if joint.locked:
                data.eq_active[self.ids[f"lock_{joint.name}"]] = True
        mujoco.mj_kinematics(model, data)
        tip = model.body("carrier_tip").id
        self.set_object_pose(data, data.xpos[tip], data.xquat[tip])

    def place_free_object(self, model: mujoco.MjModel, data: mujoco.MjData, rng) -> None:
        """Initial pose of an object without a mechanism (tasks that have one override)."""
        raise NotImplementedError(f"task {self.name!r} must place its free object")

    def set_object_pose(self, data: mujoco.MjData, pos, quat) -> None:
        adr, dof = self.ids["object_qpos"], self.ids["object_dof"]
        data.qpos[adr : adr + 3] = pos
        data.qpos[adr + 3 : adr + 7] = quat
        data.qvel[dof : dof + 6] = 0.0

    def joint_pos(self, data: mujoco.MjData, name: str) -> float:
        return float(data.qpos[self.ids[f"{name}_qpos"]])

    def physics_step(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Called before every physics step: update locks, drop the weld at the lift's top."""
        if not self.mechanism():
            return
        self.update_locks(data)
        lift_top = self.mechanism()[-1].range[1]
        if data.eq_active[self.ids["weld"]] and self.joint_pos(data, LIFT_JOINT) > lift_top - _EPS:
            data.eq_active[self.ids["weld"]] = False

    def unlocked(self, data: mujoco.MjData) -> bool:
        """The physical condition that frees the lift (tasks with a locked lift override)."""
        return True

    def update_locks(self, data: mujoco.MjData) -> None:
        """The lift lock, with hysteresis: it opens only when `unlocked()` holds and closes
        again only with the object back at the bottom and the condition gone, so the small
        creep of a soft constraint under a hard pull can never open it."""
        lock = self.ids.get(f"lock_{LIFT_JOINT}")
        if lock is None:
            return
        free = self.unlocked(data)
        if data.eq_active[lock] and free:
            data.eq_active[lock] = False
        elif not data.eq_active[lock] and not free:
            data.eq_active[lock] = self.joint_pos(data, LIFT_JOINT) < SEATED

    def released(self, data: mujoco.MjData) -> bool:
        """Whether the object has come off its mount (always, without a mechanism)."""
        return "weld" not in self.ids or not data.eq_active[self.ids["weld"]]

    # ----- outcome --------------------------------------------------------------------
    def object_pos(self, data: mujoco.MjData) -> np.ndarray:
        return data.xpos[self.ids["object"]].copy()

    def in_bowl(self, data: mujoco.MjData) -> bool:
        pos = self.object_pos(data)
        offset = np.abs(pos[:2] - scene.BOWL_CENTER[:2])
        return bool(np.all(offset < scene.BOWL_RADIUS) and pos[2] < scene.BOWL_CENTER[2] + 0.06)

    # ----- task-specific observation and perturbation hooks ------------------------------
    def wrist_view(self, image: np.ndarray) -> np.ndarray:
        """The wrist camera as this task's lighting leaves it (unchanged by default)."""
        return image

    def disturb(self, model: mujoco.MjModel, data: mujoco.MjData, rng) -> None:
        """Human disturbance: move the object somewhere new (tasks that support it)."""
        raise NotImplementedError(f"task {self.name!r} has no human disturbance")
