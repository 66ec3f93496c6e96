"""The simulated tactile benchmark: a MuJoCo Panda with a 15 x 8 tactile pad on one finger,
the paper's five tasks, scripted experts and a gymnasium environment.

    env = make_env("tight_shaft", seed=0)
    expert = make_demonstrator(env)
    obs, info = env.reset(); expert.reset(seed=0)  # the expert after the env
    obs, reward, terminated, truncated, info = env.step(expert.act(obs))
"""

from tacvla.sim.env import TacVLAEnv, make_env
from tacvla.sim.perturbations import CONDITIONS
from tacvla.sim.spaces import (
    ACTION_DIM,
    ACTION_NAMES,
    ENVIRONMENT_STATE_NAMES,
    STATE_DIM,
    STATE_NAMES,
)
from tacvla.sim.tasks import TASKS, make_demonstrator
from tacvla.sim.video import render_episode_video

__all__ = [
    "ACTION_DIM",
    "ACTION_NAMES",
    "CONDITIONS",
    "ENVIRONMENT_STATE_NAMES",
    "STATE_DIM",
    "STATE_NAMES",
    "TASKS",
    "TacVLAEnv",
    "make_demonstrator",
    "make_env",
    "render_episode_video",
]
