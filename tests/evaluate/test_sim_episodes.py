"""One short real-simulator episode per condition through the evaluation loop."""

import numpy as np
import pytest

sim = pytest.importorskip("tacvla.sim")

from tacvla import keys  # noqa: E402
from tacvla.evaluate import run_episode  # noqa: E402
from tacvla.evaluate.runner import EnvNeeds, sim_env  # noqa: E402


class HoldStill:
    """Zero motion, gripper open: a policy whose episodes must fail, whatever the task."""

    @property
    def metadata(self):
        return {"action_horizon": 4, "action_dim": sim.ACTION_DIM}

    def infer(self, observation):
        assert observation[keys.FRONT_IMAGE].shape == (32, 32, 3)
        assert observation[keys.TACTILE].shape == keys.TACTILE_SHAPE
        return {
            "actions": np.zeros((4, sim.ACTION_DIM), np.float32),
            "contact": False,
            "tactile_activity": 0.0,
        }

    def reset(self):
        pass


@pytest.mark.parametrize("condition", ["nominal", "block_camera", "human_disturbance", "dim_light"])
def test_one_short_episode_per_condition(condition):
    task = "in_box" if condition == "human_disturbance" else next(iter(sim.TASKS))
    env, prompt = sim_env(task, condition, 32, EnvNeeds())
    assert prompt == sim.TASKS[task].prompt and prompt
    fields = run_episode(
        HoldStill(), env, seed=1_000_000, execute_steps=2, prompt=prompt, max_steps=6
    )
    assert fields["steps"] == 6 and not fields["success"]
    assert fields["first_contact_step"] is None  # an open, still gripper touches nothing
