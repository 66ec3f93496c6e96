"""The mechanisms are physical: the wrong manipulation does not free the object."""

import numpy as np
import pytest
from conftest import run_until


def pull_up(env, grip: float, steps: int = 8) -> None:
    for _ in range(steps):
        env.step(np.array([0, 0, 0.03, 0, 0, 0, grip]))


@pytest.mark.parametrize("task", ["press_clip", "shaft_rotation", "slide_pull"])
def test_a_plain_pull_does_not_unlock(env_cache, task):
    env, expert = env_cache(task)
    run_until(env, expert, "grasp", seed=4)
    grip = 0.45 if task == "press_clip" else 1.0  # a clip pressed lightly stays latched
    for _ in range(expert.grasp_steps):
        env.step(np.array([0, 0, 0, 0, 0, 0, grip]))
    pull_up(env, grip)
    assert not env.task.released(env.data)
    assert env.task.joint_pos(env.data, "lift") < 0.003


@pytest.mark.parametrize(("grip", "frees"), [(0.6, False), (1.0, True)])
def test_tight_shaft_needs_a_firm_grip(env_cache, grip, frees):
    env, expert = env_cache("tight_shaft")
    run_until(env, expert, "grasp", seed=4)
    for _ in range(expert.grasp_steps):
        env.step(np.array([0, 0, 0, 0, 0, 0, grip]))
    pull_up(env, grip, steps=10)
    assert env.task.released(env.data) == frees
