"""The five tasks of the paper: `TASKS`, by id, is the only list. Each module holds a task
(mechanism, initial state, success) and its scripted demonstrator; the task class carries
its facts (`tacvla.task_facts`: id, label, prompt, kind) and its demonstrator class."""

from __future__ import annotations

from typing import Any

from tacvla.sim.demonstrator import Demonstrator
from tacvla.sim.tasks.base import Task
from tacvla.sim.tasks.in_box import InBox
from tacvla.sim.tasks.press_clip import PressClip
from tacvla.sim.tasks.shaft_rotation import ShaftRotation
from tacvla.sim.tasks.slide_pull import SlidePull
from tacvla.sim.tasks.tight_shaft import TightShaft

TASKS: dict[str, type[Task]] = {
    task.facts.id: task for task in (TightShaft, PressClip, ShaftRotation, SlidePull, InBox)
}


def make_task(name: str) -> Task:
    if name not in TASKS:
        raise ValueError(f"task: expected one of {sorted(TASKS)}, got {name!r}")
    return TASKS[name]()


def make_demonstrator(env: Any) -> Demonstrator:
    """The scripted demonstrator of `env`'s task; it reads privileged state from `env`."""
    return env.unwrapped.task.demonstrator(env)
