"""Where an episode's grasp goes, from privileged simulator state: how close the hand came
before it first held the object, where, when, how fast and at what yaw it first held it,
how far it slid up the object while holding it on its mount, how hard it squeezed, whether
the task's lock opened, whether it let go before the bowl, where it carried the freed object
(how high, how close to the bowl), and how often the pad felt contact with nothing in hand
(the simulated pad also reads what its edge presses, the box floor included). Diagnosis
only (`benchmarks/grasp_trace.py --summary`, the `expert_offsets` probe of
`benchmarks/diagnosis_probes.py`); no benchmarked number reads it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from tacvla import keys
from tacvla.contact_rule import SIM_PAD
from tacvla.sim.scene import BOWL_CENTER

OPEN_COMMAND = 0.05  # a gripper command below this opens the hand (the expert's open is 0)


@dataclass
class GraspTrace:
    """One rollout's grasp, in metres, radians and control steps."""

    steps: int = 0
    closest: float = np.inf  # hand-to-object distance, closest before the first hold
    held: int = 0  # steps with both pads on the object
    grasp_xy: float = np.nan  # horizontal hand-to-object distance at the first hold
    grasp_dz: float = np.nan  # the hand's height above the object's centre then
    grasp_step: int = -1  # the control step of the first hold (-1: never held)
    grasp_speed: float = np.nan  # how far the hand moved on that step, m per control step
    grasp_yaw: float = np.nan  # the hand's yaw less the object's then, wrapped to [-pi, pi)
    # the hand's largest rise over the object while holding it on its mount, from its height
    # at the first hold: a grip sliding up the object (T1's slip, a T3 twist lifted early)
    slid_up: float = 0.0
    max_grip: float = 0.0  # highest gripper command while holding
    unlocked: int = 0  # held steps with the task's lock open (every held step without one)
    opened: int = 0  # steps commanded open (< 0.05) while holding, the object not in the bowl
    hand_turn: float = 0.0  # the hand's largest yaw while holding, from its yaw at the first hold
    object_turn: float = 0.0  # the object's largest yaw from its yaw at reset (T3's twist)
    empty_touch: int = 0  # steps the pad reads contact (SIM_PAD) with the object not in hand
    off_mount: bool = False
    carry_top: float = np.nan  # the hand's highest z holding the object off its mount
    bowl_gap: float = np.nan  # the object's closest horizontal approach to the bowl's centre, off
    in_bowl: bool = False
    success: bool = False


def trace_grasp(env: Any, act: Callable[[dict], np.ndarray], seed: int) -> GraspTrace:
    """Reset the simulator `env` to `seed` and run `act` (observation -> action) until the
    episode ends, recording its `GraspTrace`."""
    trace, done = GraspTrace(), False
    obs, info = env.reset(seed=seed)
    object_start, hand_start = object_yaw(env), np.nan
    while not done:
        action = np.asarray(act(obs))
        letting_go = action[6] < OPEN_COMMAND and env.object_in_hand()
        trace.opened += letting_go and not env.task.in_bowl(env.data)
        hand_before = env.ee_pos()  # a copy
        if trace.held == 0:
            gap = hand_before - env.task.object_pos(env.data)
            trace.closest = min(trace.closest, float(np.linalg.norm(gap)))
        obs, _, terminated, truncated, info = env.step(action)
        touching = bool(SIM_PAD.contact(np.asarray(obs[keys.TACTILE])))
        trace.empty_touch += touching and not info["object_in_hand"]
        if info["object_in_hand"]:
            if trace.held == 0:
                gap = env.ee_pos() - env.task.object_pos(env.data)
                trace.grasp_xy, trace.grasp_dz = float(np.linalg.norm(gap[:2])), float(gap[2])
                trace.grasp_step = trace.steps
                trace.grasp_speed = float(np.linalg.norm(env.ee_pos() - hand_before))
                hand_start = hand_yaw(env)
                trace.grasp_yaw = _turn(hand_start, object_yaw(env))
            trace.held += 1
            if not env.task.released(env.data):
                rise = env.ee_pos()[2] - env.task.object_pos(env.data)[2] - trace.grasp_dz
                trace.slid_up = max(trace.slid_up, float(rise))
            trace.hand_turn = max(trace.hand_turn, _turn(hand_yaw(env), hand_start))
            trace.max_grip = max(trace.max_grip, float(action[6]))
            trace.unlocked += env.task.unlocked(env.data)
        trace.object_turn = max(trace.object_turn, _turn(object_yaw(env), object_start))
        trace.off_mount |= env.task.released(env.data)
        if trace.off_mount:
            gap = np.linalg.norm(env.task.object_pos(env.data)[:2] - BOWL_CENTER[:2])
            trace.bowl_gap = float(np.fmin(trace.bowl_gap, gap))
            if info["object_in_hand"]:
                trace.carry_top = float(np.fmax(trace.carry_top, env.ee_pos()[2]))
        trace.in_bowl |= env.task.in_bowl(env.data)
        trace.steps += 1
        done = info["success"] or terminated or truncated
    trace.success = bool(info["success"])
    return trace


def _yaw(rotation: np.ndarray) -> float:
    """The yaw about world z of a body whose x axis is horizontal (the downward hand, the
    upright object), rad."""
    return float(np.arctan2(rotation[1, 0], rotation[0, 0]))


def hand_yaw(env: Any) -> float:
    """The hand's yaw about world z, rad."""
    return _yaw(env.ee_rot())


def object_yaw(env: Any) -> float:
    """The object's yaw about world z, rad (T3: the twist plus the mount's)."""
    return _yaw(env.data.xmat[env.task.ids["object"]].reshape(3, 3))


def _turn(yaw: float, start: float) -> float:
    """The signed turn from `start` to `yaw`, wrapped to [-pi, pi)."""
    return float((yaw - start + np.pi) % (2 * np.pi) - np.pi)
