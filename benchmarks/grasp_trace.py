"""Where a trained policy's gripper goes, next to the scripted expert's, on one seed.

    python benchmarks/grasp_trace.py cache/benchmark/full/train/tacvla/all/policy \\
        --task tight_shaft --seed 0

Prints one row every `--every` control steps for the expert, then for the policy: the
gripper's horizontal distance to the object (mm), its height above it (mm), the gripper
command, whether both pads hold the object, whether the task's lock is open (privileged
simulator state) and the tactile pad's summed reading (what the policy feels). A seed below
1,000,000 is a demonstration seed (the policy may have trained on it); from 1,000,000 on it
is an evaluation seed. This is how the README's "closes 3-4 cm beside the object" was read.

With `--summary N` it rolls the policy out on N seeds from `--seed` and prints one row per
episode instead: where it fails (closest approach before closing the gripper, steps holding
the object, the horizontal hand-to-object distance and the hand's height above the object's
centre when it first holds, the highest gripper command while holding, steps holding it
with the task's lock open, whether the object came off its mount and reached the bowl). On
press clip the lock opens only with the pads on the tabs (the object's mid-height) under a
command above 0.55 (the expert closes at 0.45, then squeezes at 0.55 and 0.65).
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


def _row(who: str, env: Any, obs: dict, action: np.ndarray, step: int) -> str:
    obj, hand = env.task.object_pos(env.data), env.ee_pos()
    return (
        f"{who:<7} {step:>4} {np.linalg.norm(hand[:2] - obj[:2]) * 1000:>8.1f} "
        f"{(hand[2] - obj[2]) * 1000:>8.1f} {action[6]:>6.2f} {env.object_in_hand()!s:>5} "
        f"{env.task.unlocked(env.data)!s:>8} {obs[keys.TACTILE].sum():>7.0f}"
    )


def _expert(env: Any, seed: int) -> Callable[[dict], np.ndarray]:
    expert = make_demonstrator(env)
    expert.reset(seed)
    return expert.act


def _policy(policy: Any, steps: int, prompt: str) -> Callable[[dict], np.ndarray]:
    broker = ActionChunkBroker(policy, steps)
    broker.reset()
    return lambda obs: broker.step({**obs, keys.PROMPT: prompt})["action"]


@dataclasses.dataclass
class _Episode:
    """What `--summary` records of one rollout."""

    steps: int = 0
    closest: float = np.inf  # m, closest hand-to-object approach before the first hold
    held: int = 0  # steps with both pads on the object
    grasp: float = np.nan  # m, horizontal hand-to-object distance at the first hold
    grasp_dz: float = np.nan  # m, the hand's height above the object's centre then
    max_grip: float = 0.0  # highest gripper command while holding
    unlocked: int = 0  # held steps with the task's lock open
    off: bool = False
    bowl: bool = False
    success: bool = False

    def row(self, seed: int) -> str:
        return (
            f"{seed:>8} {self.steps:>5} {self.closest * 1000:>10.1f} {self.held:>5} "
            f"{self.grasp * 1000:>8.1f} {self.grasp_dz * 1000:>8.1f} {self.max_grip:>8.2f} "
            f"{self.unlocked:>8} "
            f"{self.off!s:>9} {self.bowl!s:>7} {self.success!s:>7}"
        )


def _roll_out(env: Any, act: Callable[[dict], np.ndarray], seed: int) -> _Episode:
    episode, done = _Episode(), False
    obs, info = env.reset(seed=seed)
    while not done:
        action = np.asarray(act(obs))
        if episode.held == 0:
            gap = env.ee_pos() - env.task.object_pos(env.data)
            episode.closest = min(episode.closest, float(np.linalg.norm(gap)))
        obs, _, terminated, truncated, info = env.step(action)
        if info["object_in_hand"]:
            if episode.held == 0:
                gap = env.ee_pos() - env.task.object_pos(env.data)
                episode.grasp = float(np.linalg.norm(gap[:2]))
                episode.grasp_dz = float(gap[2])
            episode.held += 1
            episode.max_grip = max(episode.max_grip, float(action[6]))
            episode.unlocked += env.task.unlocked(env.data)
        episode.off |= env.task.released(env.data)
        episode.bowl |= env.task.in_bowl(env.data)
        episode.steps += 1
        done = info["success"] or terminated or truncated
    episode.success = bool(info["success"])
    return episode


def summarize(args: Args, method: Any, policy: Any, steps: int, prompt: str) -> None:
    print(f"{'seed':>8} {'steps':>5} {'closest mm':>10} {'held':>5} {'grasp mm':>8} "
          f"{'dz mm':>8} {'max grip':>8} {'unlocked':>8} {'off mount':>9} {'in bowl':>7} "
          f"{'success':>7}")  # fmt: skip
    totals = np.zeros(5)
    for seed in range(args.seed, args.seed + args.summary):
        env = _make(args, method)
        episode = _roll_out(env, _policy(policy, steps, prompt), seed)
        env.close()
        totals += [
            episode.held > 0,
            episode.unlocked > 0,
            episode.off,
            episode.bowl,
            episode.success,
        ]
        print(episode.row(seed))
    print(f"episodes that held / unlocked while held / came off / reached the bowl / succeeded: "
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
    print(f"{'who':<7} {'step':>4} {'dxy mm':>8} {'dz mm':>8} {'grip':>6} {'held':>5} "
          f"{'unlocked':>8} {'tactile':>7}")  # fmt: skip
    for who in ("expert", "policy"):
        env = _make(args, method)
        obs, info = env.reset(seed=args.seed)
        act = _expert(env, args.seed) if who == "expert" else _policy(policy, steps, prompt)
        step, done = 0, False
        while not done:
            action = np.asarray(act(obs))
            if step % args.every == 0:
                print(_row(who, env, obs, action, step))
            obs, _, terminated, truncated, info = env.step(action)
            step += 1
            done = info["success"] or terminated or truncated
        print(f"{who:<7} ends at step {step}: {'success' if info['success'] else 'failure'}")
        env.close()


if __name__ == "__main__":
    trace(tyro.cli(Args))
