"""`tacvla sim render` (an expert episode to mp4) and `tacvla sim bench` (control steps per
second per task, and the wall time of expert episodes)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro
from tqdm import tqdm

from tacvla import keys
from tacvla.provenance import write_result_json
from tacvla.sim.env import make_env
from tacvla.sim.tasks import TASKS, make_demonstrator
from tacvla.sim.video import render_episode_video


@dataclass(frozen=True)
class Render:
    """Roll out the scripted expert and write a video of what it saw and felt."""

    task: str = "tight_shaft"
    seed: int = 0
    out: Path = Path("cache/sim/episode.mp4")
    condition: str = "nominal"
    image_size: int = 96


@dataclass(frozen=True)
class Bench:
    """Control steps per second per task, with cameras + tactile and physics only."""

    tasks: tuple[str, ...] = tuple(TASKS)
    steps: int = 60  # control steps timed per task and mode
    episodes: int = 0  # also time this many expert episodes per task (no recording)
    image_size: int = 96
    json: Path | None = None


def run_expert_episode(env, expert, seed: int) -> tuple[list[dict], dict]:
    """One expert episode; returns the observations (first to last) and the final info."""
    obs, info = env.reset(seed=seed)
    expert.reset(seed=seed)
    observations = [obs]
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        observations.append(obs)
        done = terminated or truncated
    return observations, info


def render(args: Render) -> None:
    env = make_env(args.task, condition=args.condition, image_size=args.image_size)
    observations, info = run_expert_episode(env, make_demonstrator(env), args.seed)
    frames = [(o[keys.FRONT_IMAGE], o[keys.WRIST_IMAGE]) for o in observations]
    tactile = [o[keys.TACTILE] for o in observations]
    contact = [bool(env.contact_rule.contact(t)) for t in tactile]
    path = render_episode_video(frames, tactile, contact, args.out)
    print(f"{path}: {len(frames)} frames, success={info['success']}")


def _steps_per_s(env, steps: int, observe: bool) -> tuple[float, float]:
    """Control steps per second of wall time and of this process's CPU time."""
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    start, cpu_start = time.perf_counter(), time.process_time()
    for _ in range(steps):
        action = np.concatenate([rng.uniform(-0.01, 0.01, 6), [0.0]])
        if observe:
            env.step(action)
        else:
            env.advance(action)
    return steps / (time.perf_counter() - start), steps / (time.process_time() - cpu_start)


def bench(args: Bench) -> None:
    modes = ("steps_per_s", "physics_steps_per_s", "cpu_steps_per_s", "cpu_physics_steps_per_s")
    result: dict[str, dict] = {mode: {} for mode in modes}
    if args.episodes:
        result["expert_episodes"] = {}
    for task in tqdm(args.tasks, desc="tasks"):
        env = make_env(task, image_size=args.image_size)
        wall, cpu = _steps_per_s(env, args.steps, observe=True)
        result["steps_per_s"][task], result["cpu_steps_per_s"][task] = wall, cpu
        wall, cpu = _steps_per_s(env, args.steps, observe=False)
        result["physics_steps_per_s"][task], result["cpu_physics_steps_per_s"][task] = wall, cpu
        if args.episodes:
            expert = make_demonstrator(env)
            # CPU time too: on a shared machine wall time mostly measures the neighbours
            start, cpu_start, successes, steps = time.perf_counter(), time.process_time(), 0, 0
            for seed in range(args.episodes):
                observations, info = run_expert_episode(env, expert, seed)
                successes += info["success"]
                steps += len(observations) - 1
            result["expert_episodes"][task] = {
                "episodes": args.episodes,
                "wall_s": time.perf_counter() - start,
                "cpu_s": time.process_time() - cpu_start,
                "success_rate": successes / args.episodes,
                "mean_steps": steps / args.episodes,
            }
        env.close()
    print("control steps/s, wall (per CPU-second): cameras + tactile | physics only")
    for task in args.tasks:
        row = [result[mode][task] for mode in modes]
        print(f"{task:<16}{row[0]:>8.1f} ({row[2]:.1f}) | {row[1]:>8.1f} ({row[3]:.1f})")
    for task, row in result.get("expert_episodes", {}).items():
        print(
            f"{task:<16} {row['episodes']} expert episodes: {row['wall_s']:.1f} s wall, "
            f"{row['cpu_s']:.1f} s CPU, "
            f"success {row['success_rate']:.0%}, {row['mean_steps']:.0f} steps each"
        )
    if args.json is not None:
        write_result_json(args.json, result)


def main(argv: list[str]) -> None:
    """`tacvla sim render ...` or `tacvla sim bench ...`."""
    command = tyro.cli(Render | Bench, args=argv)  # type: ignore[arg-type]
    if isinstance(command, Render):
        render(command)
    else:
        bench(command)
