"""Where a trained policy's gripper goes, next to the scripted expert's, on one seed.

    python benchmarks/grasp_trace.py cache/benchmark/full/train/tacvla/all/policy \\
        --task tight_shaft --seed 0

Prints one row every `--every` control steps for the expert, then for the policy: the
gripper's horizontal distance to the object (mm), its height above it (mm), the gripper
command and whether both pads hold the object (privileged simulator state). A seed below
1,000,000 is a demonstration seed (the policy may have trained on it); from 1,000,000 on it
is an evaluation seed. This is how the README's "closes 3-4 cm beside the object" was read.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import tyro

from tacvla import keys
from tacvla.methods import load_exported
from tacvla.serve.broker import ActionChunkBroker
from tacvla.sim import TASKS, make_env
from tacvla.sim.experts import make_expert


@dataclasses.dataclass(frozen=True)
class Args:
    policy: tyro.conf.Positional[str]
    """Exported policy folder (`<train output>/policy`)."""
    task: str = "tight_shaft"
    seed: int = 0
    every: int = 5
    image_size: int = 96


def _row(who: str, env: Any, action: np.ndarray, step: int) -> str:
    obj, hand = env.task.object_pos(env.data), env.ee_pos()
    return (
        f"{who:<7} {step:>4} {np.linalg.norm(hand[:2] - obj[:2]) * 1000:>8.1f} "
        f"{(hand[2] - obj[2]) * 1000:>8.1f} {action[6]:>6.2f} {env.object_in_hand()!s:>5}"
    )


def _expert(env: Any, seed: int) -> Callable[[dict], np.ndarray]:
    expert = make_expert(env)
    expert.reset(seed)
    return expert.act


def _policy(policy: Any, method: Any, prompt: str) -> Callable[[dict], np.ndarray]:
    broker = ActionChunkBroker(policy, method.execute_steps)
    broker.reset()
    return lambda obs: broker.step({**obs, keys.PROMPT: prompt})["action"]


def trace(args: Args) -> None:
    method, model = load_exported(args.policy)
    policy = method.wrap(model)
    prompt = TASKS[args.task].prompt
    print(f"{'who':<7} {'step':>4} {'dxy mm':>8} {'dz mm':>8} {'grip':>6} {'held':>5}")
    for who in ("expert", "policy"):
        env = make_env(args.task, image_size=args.image_size, point_cloud=method.data.point_cloud)
        obs, info = env.reset(seed=args.seed)
        act = _expert(env, args.seed) if who == "expert" else _policy(policy, method, prompt)
        step, done = 0, False
        while not done:
            action = np.asarray(act(obs))
            if step % args.every == 0:
                print(_row(who, env, action, step))
            obs, _, terminated, truncated, info = env.step(action)
            step += 1
            done = info["success"] or terminated or truncated
        print(f"{who:<7} ends at step {step}: {'success' if info['success'] else 'failure'}")
        env.close()


if __name__ == "__main__":
    trace(tyro.cli(Args))
