"""The five tasks of the paper, by id. Each module holds a task (mechanism, initial state,
success) and its scripted expert."""

from __future__ import annotations

from tacvla.sim.tasks.base import Task
from tacvla.sim.tasks.in_box import InBox
from tacvla.sim.tasks.press_clip import PressClip
from tacvla.sim.tasks.shaft_rotation import ShaftRotation
from tacvla.sim.tasks.slide_pull import SlidePull
from tacvla.sim.tasks.tight_shaft import TightShaft

TASKS: dict[str, type[Task]] = {
    "tight_shaft": TightShaft,
    "press_clip": PressClip,
    "shaft_rotation": ShaftRotation,
    "slide_pull": SlidePull,
    "in_box": InBox,
}


def make_task(name: str) -> Task:
    if name not in TASKS:
        raise ValueError(f"task: expected one of {sorted(TASKS)}, got {name!r}")
    return TASKS[name]()
