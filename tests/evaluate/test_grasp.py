"""`tacvla.evaluate.grasp.trace_grasp` on the press clip: the scripted expert's rollout must
trace as held, unlocked and successful, and the same expert with its squeeze capped below
the clip's force must hold the object without the lock ever opening (the distinction the
trace exists to show); an expert made to open its hand once while holding is counted. On
the shaft rotation the expert's quarter turn shows in the hand's and the object's turn, and
an expert that never turns its wrist holds the object without turning or unlocking it. An
expert that never moves sideways once the clip is free carries it nowhere near the bowl.
The expert closes on the object at rest and square to it; made to sweep sideways while it
closes, or to turn on the approach, its first hold is traced moving, or turned. Its grip
slides up the tight shaft when its first squeeze is too weak, not up the clip."""

from __future__ import annotations

import numpy as np

from tacvla.evaluate.grasp import trace_grasp
from tacvla.sim import make_env
from tacvla.sim.scene import BOWL_RADIUS
from tacvla.sim.tasks import make_demonstrator


def _expert_trace(
    max_grip: float = 1.0,
    let_go_at: int | None = None,
    task: str = "press_clip",
    turn_wrist: bool = True,
    carry_sideways: bool = True,
    sweep: float = 0.0,
    approach_turn: float = 0.0,
):
    """The expert on seed 0, its command capped at `max_grip`, if given opened once at its
    `let_go_at`-th step holding the object, without `turn_wrist` never rotating, and without
    `carry_sideways` moving only up or down once the object is off its mount. Before the
    first hold, `sweep` m is added to its sideways move on every step it commands the hand
    shut, and `approach_turn` rad to its yaw move on every step."""
    env = make_env(task, image_size=32)
    expert = make_demonstrator(env)
    expert.reset(0)
    holding = [0]

    def act(obs: dict) -> np.ndarray:
        action = np.asarray(expert.act(obs), dtype=np.float64).copy()
        if not env.object_in_hand():
            action[1] += sweep if action[6] > 0 else 0.0
            action[5] += approach_turn
        action[6] = min(action[6], max_grip)
        holding[0] += env.object_in_hand()
        if holding[0] == let_go_at:
            action[6] = 0.0
        if not turn_wrist:
            action[3:6] = 0.0
        if not carry_sideways and env.task.released(env.data):
            action[:2] = 0.0
        return action

    try:
        return trace_grasp(env, act, seed=0)
    finally:
        env.close()


def test_the_expert_squeezes_the_clip_open_and_succeeds():
    grasp = _expert_trace(max_grip=1.0)
    assert grasp.success and grasp.off_mount and grasp.in_bowl
    assert grasp.held > 0 and grasp.unlocked > 0
    assert grasp.max_grip >= 0.6 and grasp.opened == 0  # it opens only over the bowl
    assert grasp.grasp_xy < 0.01 and abs(grasp.grasp_dz) < 0.01  # m: at the object's centre
    assert grasp.bowl_gap < BOWL_RADIUS and 0.1 < grasp.carry_top < 0.3  # m: lifted, over the bowl


def test_a_light_grip_holds_the_clip_without_unlocking_it():
    grasp = _expert_trace(max_grip=0.5)
    assert grasp.held > 0 and grasp.max_grip == 0.5
    # it times out holding the locked object and pulling on it, never letting go
    assert grasp.opened == 0
    assert grasp.unlocked == 0 and not grasp.off_mount and not grasp.success
    assert np.isnan(grasp.bowl_gap) and np.isnan(grasp.carry_top)  # nothing was carried


def test_letting_go_of_the_held_object_is_counted():
    grasp = _expert_trace(max_grip=1.0, let_go_at=3)
    assert grasp.opened == 1


def test_a_carry_that_never_moves_sideways_stays_far_from_the_bowl():
    grasp = _expert_trace(carry_sideways=False)
    assert grasp.off_mount and not grasp.in_bowl and not grasp.success
    assert grasp.bowl_gap > 0.15 and grasp.carry_top > 0.1  # m: lifted where it was freed


def test_the_quarter_turn_shows_in_the_hand_and_the_object():
    grasp = _expert_trace(task="shaft_rotation")
    assert grasp.success and grasp.unlocked > 0
    assert np.deg2rad(85) <= grasp.object_turn <= np.deg2rad(100)  # the hinge stops at 90
    assert grasp.hand_turn >= np.deg2rad(85)
    clip = _expert_trace()
    assert abs(clip.object_turn) < np.deg2rad(5) and abs(clip.hand_turn) < np.deg2rad(5)


def test_a_hand_that_never_turns_holds_the_shaft_locked():
    grasp = _expert_trace(task="shaft_rotation", turn_wrist=False)
    assert grasp.held > 0 and grasp.unlocked == 0 and not grasp.success
    assert grasp.object_turn < np.deg2rad(10) and grasp.hand_turn < np.deg2rad(10)


def test_an_open_hand_pressed_on_the_box_floor_feels_contact_holding_nothing():
    """The simulated pad reads the in-box floor under an empty hand (what a policy that
    descends too low feels); the expert, which closes above it, feels contact only with the
    object. Both episodes start at the expert's hover pose over the object."""
    env = make_env("in_box", image_size=32)
    expert = make_demonstrator(env)
    expert.reset(0)

    def descend_open(obs: dict) -> np.ndarray:
        if expert.phase in ("approach", "descend"):
            return np.asarray(expert.act(obs))
        return np.array([0, 0, -0.01, 0, 0, 0, 0.0])  # then straight down, hand open

    try:
        pressed = trace_grasp(env, descend_open, seed=0)
    finally:
        env.close()
    assert pressed.held == 0 and pressed.empty_touch > 10
    clean = _expert_trace(task="in_box")
    assert clean.success and clean.empty_touch <= 2


def test_the_expert_first_holds_at_rest_and_square_to_the_object():
    grasp = _expert_trace()
    assert 5 < grasp.grasp_step < grasp.steps
    assert grasp.grasp_speed < 1e-3  # m per step
    assert abs(grasp.grasp_yaw) < 0.01  # rad


def test_a_hand_sweeping_as_it_closes_is_traced_moving_at_the_first_hold():
    grasp = _expert_trace(sweep=0.005)
    assert grasp.held > 0 and grasp.grasp_speed > 2e-3


def test_a_hand_turned_on_the_approach_is_traced_at_its_yaw():
    grasp = _expert_trace(approach_turn=0.1)
    assert grasp.held > 0 and 0.05 < grasp.grasp_yaw < 0.2  # rad, the way it turned


def test_a_grip_sliding_up_the_tight_shaft_is_traced():
    # Seed 0's expert first squeezes at 0.84 of full, below what the fit needs: the hand rises
    # over the shaft, and at 12 mm the expert re-grasps harder (TightShaftDemonstrator).
    slipped = _expert_trace(task="tight_shaft")
    assert slipped.success and slipped.slid_up > 0.008  # m
    firm = _expert_trace()  # the press clip, squeezed fully
    assert firm.success and firm.slid_up < 0.002
