"""`benchmarks/grasp_trace.py --summary` on the press clip: the scripted expert's rollout
must count as held, unlocked and successful, and the same expert with its squeeze capped
below the clip's force must hold the object without ever unlocking it (the distinction
the summary exists to show)."""

from __future__ import annotations

import numpy as np

import benchmark_scripts
from tacvla.sim import make_env
from tacvla.sim.tasks import make_demonstrator


def _expert_episode(grasp_trace, max_grip: float):
    env = make_env("press_clip", image_size=32)
    expert = make_demonstrator(env)
    expert.reset(0)

    def act(obs: dict) -> np.ndarray:
        action = np.asarray(expert.act(obs), dtype=np.float64).copy()
        action[6] = min(action[6], max_grip)
        return action

    try:
        return grasp_trace._roll_out(env, act, seed=0)
    finally:
        env.close()


def test_the_expert_squeezes_the_clip_open_and_succeeds():
    episode = _expert_episode(benchmark_scripts.load("grasp_trace"), max_grip=1.0)
    assert episode.success and episode.off
    assert episode.held > 0 and episode.unlocked > 0
    assert episode.max_grip >= 0.6
    assert episode.grasp < 0.01  # m: the expert closes on the object's centre


def test_a_light_grip_holds_the_clip_without_unlocking_it():
    episode = _expert_episode(benchmark_scripts.load("grasp_trace"), max_grip=0.5)
    assert episode.held > 0
    assert episode.unlocked == 0 and not episode.off and not episode.success
