"""50-seed expert success per task (slow: run with `-m slow`)."""

import pytest

from tacvla.sim import TASKS, make_demonstrator, make_env
from tacvla.sim.cli import run_expert_episode


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(TASKS))
def test_expert_success_rate(task):
    env = make_env(task)
    expert = make_demonstrator(env)
    successes = sum(run_expert_episode(env, expert, seed)[1]["success"] for seed in range(50))
    env.close()
    assert successes >= 48, f"{task}: {successes}/50"
