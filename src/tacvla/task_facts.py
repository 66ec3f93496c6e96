"""What every layer may know about the five tasks without building them: id, table label,
prompt and kind, in the paper's order (Table I: T1-T4, then in-box picking).

A light module (no MuJoCo), so that reports and the benchmark can label and group tasks
without importing the simulator. The task classes (`tacvla.sim.tasks`) read their id and
prompt from here, and `tacvla.sim.tasks.TASKS` lists exactly these ids in this order
(tests/sim/test_env.py checks it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

TaskKind = Literal["disassembly", "picking"]


@dataclass(frozen=True)
class TaskFacts:
    """One task's facts: `id` names it everywhere (datasets, caches, CLI), `label` is the
    column the tables print, `prompt` is the language instruction its episodes carry."""

    id: str
    label: str
    prompt: str
    kind: TaskKind


TIGHT_SHAFT = TaskFacts(
    "tight_shaft",
    "T1 tight shaft",
    "Disassemble the object from the shaft and place it in the bowl.",
    "disassembly",
)
PRESS_CLIP = TaskFacts(
    "press_clip",
    "T2 press clip",
    "Press the clip and pull the object out, then place it in the bowl.",
    "disassembly",
)
SHAFT_ROTATION = TaskFacts(
    "shaft_rotation",
    "T3 shaft rotation",
    "Twist the object 90 degrees and pull it out from the shaft, then place it in the bowl.",
    "disassembly",
)
SLIDE_PULL = TaskFacts(
    "slide_pull",
    "T4 slide pull",
    "Slide the object inward and pull it out, then place it in the bowl.",
    "disassembly",
)
IN_BOX = TaskFacts(
    "in_box",
    "in-box picking",
    "Explore inside the box until contact is established, then grasp the object and "
    "place it in the bowl.",
    "picking",
)

TASK_FACTS: dict[str, TaskFacts] = {
    facts.id: facts for facts in (TIGHT_SHAFT, PRESS_CLIP, SHAFT_ROTATION, SLIDE_PULL, IN_BOX)
}
TASK_IDS: tuple[str, ...] = tuple(TASK_FACTS)
DISASSEMBLY_TASKS: tuple[str, ...] = tuple(
    facts.id for facts in TASK_FACTS.values() if facts.kind == "disassembly"
)
