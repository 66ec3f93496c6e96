"""A one-dimensional 'reach' env and a scripted chunk policy for the evaluation loop."""

from __future__ import annotations

import json
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from tacvla import keys
from tacvla.contact_rule import SIM_PAD
from tacvla.methods import Chunking, Method, OptimizerDefaults, register

HORIZON, ACTION_DIM, STEP = 4, 7, 0.1
TIME_LIMIT = 30


class ReachEnv:
    """x starts at 0 and moves by action[0]; the pad touches when x > 0.55; success at the
    seed's goal. Even seeds put the goal at 1.0 (reached at step 10), odd ones out of reach."""

    contact_rule = SIM_PAD

    def reset(self, seed: int):
        self.x, self.t = 0.0, 0
        self.goal = 1.0 if seed % 2 == 0 else 10.0
        return self._obs(), {"success": False}

    def step(self, action):
        self.x += float(action[0])
        self.t += 1
        success = self.x >= self.goal - 1e-6
        return self._obs(), 0.0, success, self.t >= TIME_LIMIT, {"success": success}

    def _obs(self):
        tactile = np.zeros(keys.TACTILE_SHAPE, np.float32)
        if self.x > 0.55:
            tactile[:2, :2] = 50.0  # four taxels well above the contact threshold
        image = np.full((16, 16, 3), int(min(self.x, 1.0) * 255), np.uint8)
        return {
            keys.STATE: np.array([self.x], np.float32),
            keys.TACTILE: tactile,
            keys.FRONT_IMAGE: image,
            keys.WRIST_IMAGE: image,
        }


def reach_env(task: str, condition: str, image_size: int, needs):
    return ReachEnv(), f"reach ({task}, {condition})"


ENV_LOG = "envs_built.txt"


def logged_reach_env(task: str, condition: str, image_size: int, needs):
    """`reach_env` that appends `<pid>/<task>/<condition>` to `$TACVLA_TEST_CENSUS_DIR/`
    `ENV_LOG` for every env it builds."""
    with open(Path(os.environ[CENSUS_DIR_VARIABLE]) / ENV_LOG, "a") as log:
        log.write(f"{os.getpid()}/{task}/{condition}\n")
    return reach_env(task, condition, image_size, needs)


class ScriptedPolicy:
    """Always moves forward by STEP; reports contact from the tactile frame."""

    infer_calls = 0

    @property
    def metadata(self):
        spec = {
            keys.STATE: {"shape": [1], "dtype": "float32"},
            keys.TACTILE: {"shape": list(keys.TACTILE_SHAPE), "dtype": "float32"},
            keys.FRONT_IMAGE: {"shape": [16, 16, 3], "dtype": "uint8"},
            keys.WRIST_IMAGE: {"shape": [16, 16, 3], "dtype": "uint8"},
        }
        return {
            "action_horizon": HORIZON,
            "action_dim": ACTION_DIM,
            "prompt": "reach",
            "observation_spec": spec,
            "contact_rule": SIM_PAD.as_dict(),
        }

    def infer(self, observation):
        assert observation[keys.PROMPT].startswith("reach")
        ScriptedPolicy.infer_calls += 1
        actions = np.zeros((HORIZON, ACTION_DIM), np.float32)
        actions[:, 0] = STEP
        tactile = observation[keys.TACTILE]
        contact, active = bool(SIM_PAD.contact(tactile)), float(SIM_PAD.activity(tactile))
        return {"actions": actions, "contact": contact, "tactile_activity": active}

    def reset(self):
        pass


class HistoryPolicy(ScriptedPolicy):
    """Keeps every frame it is shown, like the diffusion baselines' observation history."""

    def __init__(self):
        self.seen: list[float] = []

    def infer(self, observation):
        self.seen.append(float(observation[keys.STATE][0]))
        return super().infer(observation)

    def observe(self, observation):
        self.seen.append(float(observation[keys.STATE][0]))


SCRIPTED = register(
    Method(
        name="scripted",
        label="Scripted",
        description="test double for the evaluation loop",
        default_config="none",
        optimizer=OptimizerDefaults(lr=0.0, betas=(0.9, 0.9), weight_decay=0.0, ema_decay=None),
        build=lambda name, stats, overrides: None,
        save=lambda model, directory: directory.mkdir(parents=True, exist_ok=True),
        load=lambda directory: SimpleNamespace(config=None),
        wrap=lambda model: ScriptedPolicy(),
        resolve_config=lambda name, overrides: None,
        chunking=lambda config: Chunking(n_obs_steps=1, action_horizon=HORIZON, execute_steps=3),
    )
)


CENSUS_DIR_VARIABLE = "TACVLA_TEST_CENSUS_DIR"


class CensusEnv:
    """The real simulated task; after every reset it writes which threads its process runs
    (names, OpenBLAS's and torch's counts) to `$TACVLA_TEST_CENSUS_DIR/<pid>.json`."""

    def __init__(self, env):
        self.env = env
        self.contact_rule = env.contact_rule

    def reset(self, seed: int):
        import torch

        from tacvla.threads import openblas_threads, thread_names

        observation, info = self.env.reset(seed=seed)
        census = {
            "threads": dict(thread_names()),
            "openblas": openblas_threads(),
            "torch": torch.get_num_threads(),
        }
        path = Path(os.environ[CENSUS_DIR_VARIABLE]) / f"{os.getpid()}.json"
        path.write_text(json.dumps(census))
        return observation, info

    def step(self, action):
        return self.env.step(action)


def census_sim_env(task: str, condition: str, image_size: int, needs):
    from tacvla.evaluate.runner import sim_env

    env, _ = sim_env(task, condition, image_size, needs)
    return CensusEnv(env), "reach (the simulated task)"
