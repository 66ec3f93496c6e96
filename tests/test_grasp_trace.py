"""`benchmarks/grasp_trace.py`'s handover probe: with `--expert-until`, the scripted expert
drives the episode until its phase machine enters the phase, and the policy only from the
next step on. A policy that never moves and never closes the hand shows which of the two
acted: it holds nothing alone, and holds the clip where the expert grasped it once the
expert hands over a hold. A policy that pulls up on the locked shaft rotation slides its
grip up the object, unless the still-while-locked probe drops its position steps there."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
import torch

from benchmark_scripts import load
from tacvla import keys
from tacvla.evaluate.grasp import hand_yaw, object_yaw, trace_grasp
from tacvla.model.tactile import shift_rows
from tacvla.sim import TASKS, make_env

grasp_trace = load("grasp_trace")


class _StillOpenPolicy:
    """Chunks of 4 actions that neither move nor close the hand; counts its calls."""

    def __init__(self) -> None:
        self.infers = 0
        self.first_tactile: float | None = None

    def reset(self) -> None:
        pass

    def infer(self, observation: Any) -> dict:
        if self.first_tactile is None:
            self.first_tactile = float(np.sum(observation[keys.TACTILE]))
        self.infers += 1
        return {"actions": np.zeros((4, 7), np.float32), "contact": False, "tactile_activity": 0.0}


def _trace(expert_until: str | None, offset_mm: float = 0.0) -> tuple[Any, _StillOpenPolicy]:
    args = grasp_trace.Args(
        policy="unused", task="press_clip", expert_until=expert_until, grasp_offset_mm=offset_mm
    )
    env, policy = make_env("press_clip", image_size=32), _StillOpenPolicy()
    act = grasp_trace._policy(args, policy, 4, TASKS["press_clip"].prompt, env, 0)
    try:
        return trace_grasp(env, act, seed=0), policy
    finally:
        env.close()


class _HistoryPolicy(_StillOpenPolicy):
    """The same, keeping an observation history as the diffusion baselines do."""

    def __init__(self) -> None:
        super().__init__()
        self.observed = 0

    def observe(self, observation: Any) -> None:
        self.observed += 1


def test_a_policy_with_a_history_sees_every_frame_as_in_evaluation():
    args = grasp_trace.Args(policy="unused", task="press_clip")
    env, policy = make_env("press_clip", image_size=32), _HistoryPolicy()
    state_clipped = grasp_trace._StateClipper(policy, np.full(17, -np.inf), np.full(17, np.inf))
    act = grasp_trace._policy(args, state_clipped, 4, TASKS["press_clip"].prompt, env, 0)
    try:
        grasp = trace_grasp(env, act, seed=0)
    finally:
        env.close()
    # a chunk every 4 steps; the 3 frames between two chunks go to observe, in order
    assert policy.infers == -(-grasp.steps // 4)
    assert policy.infers + policy.observed == grasp.steps


def test_without_a_handover_the_policy_acts_from_the_first_step():
    grasp, policy = _trace(None)
    assert grasp.held == 0 and not grasp.success
    assert policy.infers == -(-grasp.steps // 4)  # one chunk per 4 steps, from step 0


def test_handed_a_hold_the_policy_starts_from_the_experts_grasp():
    grasp, policy = _trace("extract")
    # the expert descended and closed: the first hold is at the object's centre
    assert grasp.held > 0 and grasp.grasp_xy < 0.01 and abs(grasp.grasp_dz) < 0.01
    # the policy's first observation already feels the pads on the object, and its open
    # commands let go of it at once (the expert never does away from the bowl)
    assert policy.first_tactile is not None and policy.first_tactile > 0
    assert grasp.opened >= 1 and not grasp.success
    assert policy.infers < -(-grasp.steps // 4)


def test_an_offset_grasp_lands_that_far_off_centre_in_a_direction_per_seed():
    grasp, _ = _trace("extract", offset_mm=6.0)
    assert grasp.held > 0 and 0.004 < grasp.grasp_xy < 0.008  # centred: < 2 mm (above)
    offsets = [grasp_trace.grasp_offset(seed, 6.0) for seed in (0, 1, 0)]
    assert np.allclose([np.linalg.norm(o) for o in offsets], 0.006) and offsets[0][2] == 0
    assert np.array_equal(offsets[0], offsets[2]) and not np.allclose(offsets[0], offsets[1])
    with pytest.raises(ValueError, match="needs --expert-until"):
        _trace(None, offset_mm=6.0)


def test_the_per_step_row_reports_the_hands_height_and_the_mount():
    env = make_env("press_clip", image_size=32)
    try:
        obs, _ = env.reset(seed=0)
        env.unwrapped.target_pos = env.unwrapped.ee_pos() + np.array([0.003, 0.004, 0.002])
        columns = grasp_trace._step_row("policy", env, obs, np.zeros(7), 0).split()
        hand_z_mm = env.unwrapped.ee_pos()[2] * 1000
        env.unwrapped.data.eq_active[env.unwrapped.task.ids["weld"]] = 0  # off its mount
        freed = grasp_trace._step_row("policy", env, obs, np.zeros(7), 0).split()
    finally:
        env.close()
    # who, step, dxy, dz, grip, held, unlocked, off, z, tactile, hand deg, obj deg, and the
    # controller target's lead over the hand: horizontal, up
    assert columns[7] == "False" and freed[7] == "True"  # on its mount, then off it
    assert abs(float(columns[10]) - np.rad2deg(hand_yaw(env.unwrapped))) < 0.1
    assert abs(float(columns[11]) - np.rad2deg(object_yaw(env.unwrapped))) < 0.1
    assert abs(float(columns[8]) - hand_z_mm) < 1  # the world-frame height, not dz
    assert abs(float(columns[8]) - float(columns[3])) > 1
    assert (float(columns[12]), float(columns[13])) == (5.0, 2.0)  # mm


def test_the_pad_probe_moves_rows_and_fills_with_zeros():
    pad = np.arange(15 * 8, dtype=np.float32).reshape(15, 8) + 1

    def shift(rows: int) -> np.ndarray:  # what --tactile-shift-rows feeds the policy
        return shift_rows(torch.from_numpy(pad)[None], torch.tensor([rows]))[0].numpy()

    down, up = shift(2), shift(-1)
    assert np.array_equal(down[2:], pad[:13]) and not down[:2].any()
    assert np.array_equal(up[:14], pad[1:]) and not up[14:].any()


def test_the_trace_runs_the_condition_it_is_given():
    method = type("Method", (), {"point_cloud": False, "environment_state": False})
    args = grasp_trace.Args(
        policy="unused",
        task="in_box",
        condition="human_disturbance",
        image_size=32,
        position_steps="target",  # resolved from the policy by `trace`
    )
    env = grasp_trace._make(args, method)
    try:
        assert env.condition.human_disturbance
    finally:
        env.close()
    env = grasp_trace._make(dataclasses.replace(args, condition="nominal"), method)
    try:
        assert not env.condition.human_disturbance
    finally:
        env.close()


class _PressDownPolicy:
    """Chunks of 4 steps straight down with the hand open; records the pad sums it reads."""

    def __init__(self) -> None:
        self.pads: list[float] = []

    def reset(self) -> None:
        pass

    def infer(self, observation: Any) -> dict:
        self.pads.append(float(np.sum(observation[keys.TACTILE])))
        actions = np.zeros((4, 7), np.float32)
        actions[:, 2] = -0.02
        return {"actions": actions, "contact": False, "tactile_activity": 0.0}


def _pads_pressing_the_box_floor(pad_only_holding: bool) -> list[float]:
    args = grasp_trace.Args(policy="unused", task="in_box", pad_only_holding=pad_only_holding)
    env, policy = make_env("in_box", image_size=32), _PressDownPolicy()
    act = grasp_trace._policy(args, policy, 4, TASKS["in_box"].prompt, env, 0)
    try:
        grasp = trace_grasp(env, act, seed=0)
    finally:
        env.close()
    assert grasp.held == 0 and grasp.empty_touch > 0  # the open hand presses the floor
    return policy.pads


def test_the_pad_only_holding_probe_hides_contact_with_anything_but_the_object():
    assert max(_pads_pressing_the_box_floor(pad_only_holding=False)) > 0
    assert max(_pads_pressing_the_box_floor(pad_only_holding=True)) == 0


class _StateRecorder(_StillOpenPolicy):
    def infer(self, observation: Any) -> dict:
        self.state = np.asarray(observation[keys.STATE])
        return super().infer(observation)


def test_the_state_clip_probe_reads_the_state_saturated_at_the_demonstrations_quantiles():
    from types import SimpleNamespace

    from tacvla.model.normalize import Normalizer

    stats = {keys.STATE: {"q01": [0.05, -0.1], "q99": [0.25, 0.3], "mean": [0, 0], "std": [1, 1]}}
    model = SimpleNamespace(state_normalizer=Normalizer(keys.STATE, stats, "quantile"))
    recorder = _StateRecorder()
    clipped = grasp_trace.state_clipper(recorder, model)
    clipped.infer({keys.STATE: np.array([0.49, 0.1]), keys.TACTILE: np.zeros((15, 8))})
    np.testing.assert_allclose(recorder.state, [0.25, 0.1], atol=1e-6)  # z at q99, y untouched
    clipped.infer({keys.STATE: np.array([0.0, -0.5]), keys.TACTILE: np.zeros((15, 8))})
    np.testing.assert_allclose(recorder.state, [0.05, -0.1], atol=1e-6)
    model.state_normalizer = Normalizer(keys.STATE, stats, "zscore")
    with pytest.raises(ValueError, match="quantile"):
        grasp_trace.state_clipper(recorder, model)


class _LiftingPolicy(_StillOpenPolicy):
    """Chunks that squeeze fully and step the hand 3 mm up."""

    def infer(self, observation: Any) -> dict:
        chunk = super().infer(observation)
        chunk["actions"][:, 2], chunk["actions"][:, 6] = 0.003, 1.0
        return chunk


@pytest.mark.parametrize("still", [False, True])
def test_the_still_while_locked_probe_drops_the_pull_on_a_locked_object(still: bool):
    args = grasp_trace.Args(
        policy="unused", task="shaft_rotation", expert_until="extract", still_while_locked=still
    )
    env = make_env("shaft_rotation", image_size=32)
    act = grasp_trace._policy(args, _LiftingPolicy(), 4, TASKS["shaft_rotation"].prompt, env, 0)
    try:
        grasp = trace_grasp(env, act, seed=0)
    finally:
        env.close()
    assert grasp.held > 0 and grasp.unlocked == 0  # never twisted: the lock stays closed
    if still:
        assert grasp.slid_up < 0.002 and grasp.held == grasp.steps - grasp.grasp_step
    else:
        assert grasp.slid_up > 0.01  # m: the grip slid up the shaft, and came off its top
