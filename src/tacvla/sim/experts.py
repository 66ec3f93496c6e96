"""`make_expert(env)`: the scripted expert of an environment's task."""

from __future__ import annotations

from tacvla.sim.expert import Expert
from tacvla.sim.tasks.in_box import InBoxExpert
from tacvla.sim.tasks.press_clip import PressClipExpert
from tacvla.sim.tasks.shaft_rotation import ShaftRotationExpert
from tacvla.sim.tasks.slide_pull import SlidePullExpert
from tacvla.sim.tasks.tight_shaft import TightShaftExpert

EXPERTS: dict[str, type[Expert]] = {
    "tight_shaft": TightShaftExpert,
    "press_clip": PressClipExpert,
    "shaft_rotation": ShaftRotationExpert,
    "slide_pull": SlidePullExpert,
    "in_box": InBoxExpert,
}


def make_expert(env) -> Expert:
    """The expert for `env`'s task; it reads privileged state from `env`."""
    name = env.unwrapped.task.name
    if name not in EXPERTS:
        raise ValueError(f"task: no expert for {name!r}; experts exist for {sorted(EXPERTS)}")
    return EXPERTS[name](env)
