"""In-box picking: the object lies somewhere inside an open box.

Mechanism: none; the object is a free 3.6 cm cube on the box floor. The box's wall facing
the front camera is tall, so the front view never sees inside, and the wrist camera is dim
(its image is darkened to a third, like the paper's poorly lit, occluded wrist view).
Initial state: box at a random place, object at a random place inside it.
Success: object in the bowl, released. Human disturbance: once lifting begins the object is
put back in the box at a new place, once per episode.
Demonstrator: knows only roughly where the object is (a belief a few centimetres off); it
descends there, closes, and reads the tactile pad: no contact means a miss, so it opens and
tries the next point of a search pattern until the pad reports contact.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import mujoco
import numpy as np

from tacvla import keys
from tacvla.sim.demonstrator import Demonstrator, Goal
from tacvla.sim.tasks.base import Task
from tacvla.task_facts import IN_BOX, TaskFacts

BOX_INNER = (0.08, 0.10)  # half sizes (x, y) of the box's inside (m)
WALL = 0.006
LOW_WALL, TALL_WALL = 0.07, 0.17  # the tall wall faces the front camera (+x)
FLOOR = 0.006
OBJECT_HALF = 0.018
WRIST_GAIN = 0.35
# search pattern around the believed position, along x (the fingers' narrow direction)
SEARCH_OFFSETS = (0.0, 0.022, -0.022, 0.044, -0.044)


class InBoxDemonstrator(Demonstrator):
    def reset_task(self) -> None:
        self._new_belief()

    def _new_belief(self) -> None:
        """A rough guess of where the object lies, taken once and then searched around:
        it must not follow the true object, which the fingers may push while closing."""
        self.guess: np.ndarray | None = None  # drawn at first use, after the env's reset
        self.attempt = 0

    def locate(self) -> np.ndarray:
        if self.guess is None:
            error = np.array([self.rng.normal(0, 0.02), self.rng.normal(0, 0.01), 0.0])
            self.guess = self.task.object_pos(self.env.data) + error
        offset = SEARCH_OFFSETS[self.attempt % len(SEARCH_OFFSETS)]
        belief = self.guess + np.array([offset, 0.0, 0.0])
        # the box is in plain sight: keep the open fingers off its walls
        centre = self.env.model.body_pos[self.task.ids["mount"]]
        reach = np.array([BOX_INNER[0] - 0.02, BOX_INNER[1] - 0.055])
        belief[:2] = np.clip(belief[:2], centre[:2] - reach, centre[:2] + reach)
        belief[2] = FLOOR + 0.024  # grasp above the floor, pad tip just clear of it
        return belief

    def extract(self, obs: dict) -> Goal | None:
        if self.env.contact_rule.contact(obs[keys.TACTILE]):
            return None  # touch: the object is between the fingers
        self.attempt += 1  # a miss: open, rise and try the next point
        if self.attempt >= len(SEARCH_OFFSETS):
            self._new_belief()
        self._go("approach")
        return Goal(self.env.ee_pos() + np.array([0, 0, 0.03]), 0.0, self.yaw, noisy=False)

    def on_drop(self) -> None:
        self._new_belief()
        self._go("approach")


@dataclass
class InBox(Task):
    facts: ClassVar[TaskFacts] = IN_BOX
    demonstrator: ClassVar[type[Demonstrator]] = InBoxDemonstrator
    max_steps: int = 180  # the search and a disturbance re-grasp need room
    object_half: tuple[float, float, float] = (OBJECT_HALF, OBJECT_HALF, OBJECT_HALF)
    object_rgba: tuple[float, float, float, float] = (0.35, 0.25, 0.2, 1.0)
    supports_disturbance: bool = True

    def build_mount(self, mount: mujoco.MjsBody) -> None:
        hx, hy = BOX_INNER
        rgba = [0.25, 0.22, 0.2, 1.0]
        box = mujoco.mjtGeom.mjGEOM_BOX
        mount.add_geom(
            type=box, size=[hx + WALL, hy + WALL, FLOOR / 2], pos=[0, 0, FLOOR / 2], rgba=rgba
        )
        walls = [
            ([hx + WALL, 0], [WALL, hy + WALL], TALL_WALL),
            ([-hx - WALL, 0], [WALL, hy + WALL], LOW_WALL),
            ([0, hy + WALL], [hx + WALL, WALL], LOW_WALL),
            ([0, -hy - WALL], [hx + WALL, WALL], LOW_WALL),
        ]
        for (x, y), (sx, sy), height in walls:
            mount.add_geom(type=box, size=[sx, sy, height / 2], pos=[x, y, height / 2], rgba=rgba)

    def sample_mount(self, rng: np.random.Generator) -> np.ndarray:
        return np.array([rng.uniform(0.46, 0.54), rng.uniform(-0.12, -0.04), 0.0])

    def mount_height(self) -> float:
        return 0.0

    def _random_inside(self, model: mujoco.MjModel, rng: np.random.Generator) -> np.ndarray:
        # keep the fingers (8 cm opening along y) clear of the walls
        centre = model.body_pos[self.ids["mount"]]
        offset = [rng.uniform(-0.045, 0.045), rng.uniform(-0.04, 0.04)]
        return np.array([centre[0] + offset[0], centre[1] + offset[1], FLOOR + OBJECT_HALF])

    def _place(self, model, data, pos: np.ndarray, rng: np.random.Generator) -> None:
        yaw = rng.uniform(-0.3, 0.3)
        self.set_object_pose(data, pos, [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])

    def place_free_object(self, model, data, rng) -> None:
        self._place(model, data, self._random_inside(model, rng), rng)

    def disturb(self, model, data, rng) -> None:
        old = self.object_pos(data)
        for _ in range(20):
            new = self._random_inside(model, rng)
            if np.linalg.norm(new[:2] - old[:2]) > 0.04:
                break
        self._place(model, data, new, rng)

    def wrist_view(self, image: np.ndarray) -> np.ndarray:
        return (image.astype(np.float32) * WRIST_GAIN).astype(np.uint8)
