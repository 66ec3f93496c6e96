"""Where a trained policy's gripper goes, next to the scripted expert's, on one seed.

    python benchmarks/grasp_trace.py cache/benchmark/full/train/tacvla/all/policy \\
        --task tight_shaft --seed 0

Prints one row every `--every` control steps for the expert, then for the policy: the
gripper's horizontal distance to the object (mm), its height above it (mm), the gripper
command and whether both pads hold the object (privileged simulator state). A seed below
1,000,000 is a demonstration seed (the policy may have trained on it); from 1,000,000 on it
is an evaluation seed. This is how the README's "closes 3-4 cm beside the object" was read.

With `--summary N` it rolls the policy out on N seeds from `--seed` and prints one row per
episode instead: where it fails (closest approach before closing the gripper, steps holding
the object, whether the object came off its mount and reached the bowl).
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
from tacvla.sim.tasks import make_demonstrator


@dataclasses.dataclass(frozen=True)
class Args:
    policy: tyro.conf.Positional[str]
    """Exported policy folder (`<train output>/policy`)."""
    task: str = "tight_shaft"
    seed: int = 0
    every: int = 5
    image_size: int = 96
    summary: int = 0
    """Roll out this many seeds and print one row per episode (no per-step trace)."""


def _row(who: str, env: Any, action: np.ndarray, step: int) -> str:
    obj, hand = env.task.object_pos(env.data), env.ee_pos()
    return (
        f"{who:<7} {step:>4} {np.linalg.norm(hand[:2] - obj[:2]) * 1000:>8.1f} "
        f"{(hand[2] - obj[2]) * 1000:>8.1f} {action[6]:>6.2f} {env.object_in_hand()!s:>5}"
    )


def _expert(env: Any, seed: int) -> Callable[[dict], np.ndarray]:
    expert = make_demonstrator(env)
    expert.reset(seed)
    return expert.act


def _policy(policy: Any, steps: int, prompt: str) -> Callable[[dict], np.ndarray]:
    broker = ActionChunkBroker(policy, steps)
    broker.reset()
    return lambda obs: broker.step({**obs, keys.PROMPT: prompt})["action"]


def summarize(args: Args, method: Any, policy: Any, steps: int, prompt: str) -> None:
    print(f"{'seed':>8} {'steps':>5} {'closest mm':>10} {'held':>5} {'off mount':>9} "
          f"{'in bowl':>7} {'success':>7}")  # fmt: skip
    totals = np.zeros(4)
    for seed in range(args.seed, args.seed + args.summary):
        env = _make(args, method)
        obs, info = env.reset(seed=seed)
        act = _policy(policy, steps, prompt)
        step, done, held, closest, off, bowl = 0, False, 0, np.inf, False, False
        while not done:
            action = np.asarray(act(obs))
            obj, hand = env.task.object_pos(env.data), env.ee_pos()
            if held == 0:
                closest = min(closest, float(np.linalg.norm(hand - obj)) * 1000)
            obs, _, terminated, truncated, info = env.step(action)
            held += info["object_in_hand"]
            off |= env.task.released(env.data)
            bowl |= env.task.in_bowl(env.data)
            step += 1
            done = info["success"] or terminated or truncated
        totals += [held > 0, off, bowl, info["success"]]
        print(f"{seed:>8} {step:>5} {closest:>10.1f} {held:>5} {off!s:>9} {bowl!s:>7} "
              f"{info['success']!s:>7}")  # fmt: skip
        env.close()
    print(f"episodes that held / came off / reached the bowl / succeeded: "
          f"{' / '.join(str(int(t)) for t in totals)} of {args.summary}")  # fmt: skip


def _make(args: Args, method: Any) -> Any:
    return make_env(
        args.task,
        image_size=args.image_size,
        point_cloud=method.point_cloud,
        privileged=method.environment_state,
    )


def trace(args: Args) -> None:
    method, model = load_exported(args.policy)
    policy = method.wrap(model)
    prompt = TASKS[args.task].prompt
    steps = method.execute_steps(model.config)
    if args.summary:
        summarize(args, method, policy, steps, prompt)
        return
    print(f"{'who':<7} {'step':>4} {'dxy mm':>8} {'dz mm':>8} {'grip':>6} {'held':>5}")
    for who in ("expert", "policy"):
        env = _make(args, method)
        obs, info = env.reset(seed=args.seed)
        act = _expert(env, args.seed) if who == "expert" else _policy(policy, steps, prompt)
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
