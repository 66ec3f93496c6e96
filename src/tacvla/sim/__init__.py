"""The simulated tactile benchmark: a MuJoCo Panda with a 15 x 8 tactile pad on one finger,
the paper's five tasks, scripted experts and a gymnasium environment.

    env = make_env("tight_shaft", seed=0)
    expert = make_demonstrator(env)
    obs, info = env.reset(); expert.reset(seed=0)  # the expert after the env
    obs, reward, terminated, truncated, info = env.step(expert.act(obs))

Importing this package (which any `tacvla.sim.*` import does first) has two effects, both
here and nowhere else: it sets `MUJOCO_GL=egl` unless the user chose a backend, before any
module of the package imports MuJoCo (headless rendering; MuJoCo reads the variable once,
at import), and it registers the tasks' gymnasium ids (`TacVLA/TightShaft-v0`, ...;
`env.gym_id`) so `gymnasium.make` finds them.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from tacvla.sim.env import TacVLAEnv, make_env, register_envs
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

register_envs()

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
