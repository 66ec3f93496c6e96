"""Episode conditions: the paper's robustness tests plus tactile faults.

A condition is data (a frozen dataclass); the environment reads it at reset and at every
step. `CONDITIONS` names the ones the benchmark and `make_env(condition=...)` accept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Condition:
    """How an episode departs from nominal."""

    name: str
    block_front_from_step: int | None = None  # front image black from this control step on
    light_gain: float = 1.0  # scales every light (and the headlight) of the scene
    human_disturbance: bool = False  # in-box: object put back in the box once lifting begins
    tactile_dead_fraction: float = 0.0  # fraction of taxels that never respond
    tactile_drift_rate: float = 0.0  # counts per frame of systematic baseline drift

    def front_blocked(self, step: int) -> bool:
        return self.block_front_from_step is not None and step >= self.block_front_from_step


CONDITIONS: dict[str, Condition] = {
    c.name: c
    for c in (
        Condition("nominal"),
        # The paper blocks the front camera during execution: the first frames are seen.
        Condition("block_camera", block_front_from_step=5),
        Condition("human_disturbance", human_disturbance=True),
        Condition("dim_light", light_gain=0.3),
        Condition("tactile_dead", tactile_dead_fraction=0.15),
        Condition("tactile_drift", tactile_drift_rate=0.15),
    )
}


def get_condition(name: str) -> Condition:
    if name not in CONDITIONS:
        raise ValueError(f"condition: expected one of {sorted(CONDITIONS)}, got {name!r}")
    return CONDITIONS[name]


def blank(image: np.ndarray) -> np.ndarray:
    """An occluded camera: an all-black frame of the same shape and dtype."""
    return np.zeros_like(image)
