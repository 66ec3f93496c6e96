"""The probes behind `results/diagnosis/`: where the image policies' failure lives.

    python benchmarks/diagnosis_probes.py --out results/diagnosis/probes.json

Every probe rolls out on validation seeds from `seeds.SELECTION_SEED_START` (never the
evaluation seeds) with policies trained by `benchmarks/recipes.py` (per task, 50 demos):

- `replay`: the recorded actions of training demonstrations, replayed open-loop from their
  seeds. All succeed if the action interface and the simulator are deterministic and sound.
- `execute_steps`: one policy's success for k of its H actions run per chunk.
- `noise_scale`: a TacVLA policy's success when the flow starts from `scale * N(0, I)`
  instead of `N(0, I)` (0: deterministic); how much the sampler's spread costs.
- `grip_modes`: the gripper command while the pad touches, demonstrations vs a policy, in
  three bins (open < 0.05 <= between < 0.55 <= closed): an MSE regressor averages the
  expert's open and closed modes into commands the expert never gives.
- `pose_readout`: how well a policy trained with the auxiliary pose loss
  (`pose_auxiliary_weight`) reads the object's position from pixels, on frames of held-out
  demonstrations (seeds from `seeds.VALIDATION_SEED_START`, never trained on: record them
  with `tacvla collect --task TASK --episodes 8 --seed-start 500000 --out
  cache/heldout_pose/TASK`): RMSE per axis in cm against the spread of the truth.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import numpy as np
import torch
import tyro

from tacvla import keys
from tacvla.data.lerobot_v3 import LeRobotV3Dataset
from tacvla.data.seeds import SELECTION_SEED_START
from tacvla.evaluate.rollout import run_episode
from tacvla.evaluate.runner import EnvNeeds, sim_env
from tacvla.methods import load_exported
from tacvla.provenance import write_result_json
from tacvla.serve.broker import ActionChunkBroker
from tacvla.sim import make_env

GRIP_BINS = [-1.0, 0.05, 0.55, 1.01]


@dataclasses.dataclass(frozen=True)
class Args:
    out: str = "results/diagnosis/probes.json"
    tasks: tuple[str, ...] = ("tight_shaft", "in_box")
    data_dir: str = "cache/benchmark/full/data"
    runs_dir: str = "cache/recipes"
    episodes: int = 20
    replay_episodes: int = 20
    execute_policy: str = "privileged_mlp"
    execute_steps: tuple[int, ...] = (1, 2, 5, 10)
    noise_policies: tuple[str, ...] = (
        "privileged_flow_mlp",
        "privileged_tacvla",
        "effnet_state_token",
    )
    noise_scales: tuple[float, ...] = (0.0, 0.5, 1.0)
    grip_policy: str = "privileged_mlp"
    pose_policies: tuple[str, ...] = ("effnet_pose_aux", "effnet_pose_values")
    heldout_dir: str = "cache/heldout_pose"
    pose_frames: int = 256
    probes: tuple[str, ...] = ("replay", "execute_steps", "noise_scale", "grip_modes")


def _policy_dir(args: Args, recipe: str, task: str) -> Path:
    return Path(args.runs_dir) / recipe / task / "policy"


def replay(args: Args, task: str) -> dict[str, Any]:
    dataset = LeRobotV3Dataset(Path(args.data_dir) / task)
    actions = dataset.frames()[keys.ACTION]
    wins = 0
    episodes = min(args.replay_episodes, dataset.num_episodes)
    for index in range(episodes):
        start, stop = dataset.episode_range(index)
        env = make_env(task, image_size=32)
        env.reset(seed=int(dataset.episodes[index]["tacvla/seed"]))
        for action in actions[start:stop]:
            *_, info = env.step(action)
        wins += bool(info["success"])
        env.close()
    return {"successes": wins, "episodes": episodes}


def _success(policy: Any, method: Any, task: str, k: int, episodes: int) -> dict[str, int]:
    needs = EnvNeeds(method.point_cloud, method.environment_state)
    env, prompt = sim_env(task, "nominal", 96, needs)
    seeds = range(SELECTION_SEED_START, SELECTION_SEED_START + episodes)
    wins = sum(run_episode(policy, env, seed, k, prompt)["success"] for seed in seeds)
    env.close()
    return {"successes": int(wins), "episodes": episodes}


def execute_steps(args: Args, task: str) -> dict[str, Any]:
    method, model = load_exported(_policy_dir(args, args.execute_policy, task))
    policy = method.wrap(model)
    return {
        "policy": args.execute_policy,
        **{f"k={k}": _success(policy, method, task, k, args.episodes) for k in args.execute_steps},
    }


def noise_scale(args: Args, task: str, recipe: str) -> dict[str, Any]:
    from tacvla.diagnostics import PrivilegedMLP

    method, model = load_exported(_policy_dir(args, recipe, task))
    policy = method.wrap(model)
    results: dict[str, Any] = {"policy": recipe}
    for scale in args.noise_scales:
        # The chunk policies sample without giving noise: patch in ours, scaled.
        if isinstance(model, PrivilegedMLP):
            model.sample_actions = functools.partial(  # type: ignore[method-assign]
                PrivilegedMLP.sample_actions, model, noise_scale=scale
            )
        else:
            shape = (1, model.config.action_horizon, model.config.max_action_dim)
            model.sample = functools.partial(  # type: ignore[method-assign]
                _scaled_sample, type(model).sample, model, shape, scale
            )
        results[f"scale={scale}"] = _success(
            policy, method, task, method.execute_steps(model.config), args.episodes
        )
    return results


def _scaled_sample(sample: Any, model: Any, shape: tuple, scale: float, obs: Any, **kw: Any):
    return sample(model, obs, noise=scale * torch.randn(shape), **kw)


def grip_modes(args: Args, task: str) -> dict[str, Any]:
    from tacvla.contact_rule import SIM_PAD

    frames = LeRobotV3Dataset(Path(args.data_dir) / task).frames()
    touching = SIM_PAD.contact(frames[keys.TACTILE])
    demos = np.histogram(frames[keys.ACTION][touching, 6], GRIP_BINS)[0]
    method, model = load_exported(_policy_dir(args, args.grip_policy, task))
    policy, commands = method.wrap(model), []
    needs = EnvNeeds(method.point_cloud, method.environment_state)
    env, prompt = sim_env(task, "nominal", 96, needs)
    for seed in range(SELECTION_SEED_START, SELECTION_SEED_START + 5):
        obs, _ = env.reset(seed=seed)
        broker = ActionChunkBroker(policy, method.execute_steps(model.config))
        broker.reset()
        done = False
        while not done:
            action = broker.step({**obs, keys.PROMPT: prompt})["action"]
            if SIM_PAD.contact(np.asarray(obs[keys.TACTILE])):
                commands.append(float(action[6]))
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated or info["success"]
    rollouts = np.histogram(commands, GRIP_BINS)[0]

    def fractions(counts: np.ndarray) -> dict[str, float]:
        total = max(1, int(counts.sum()))
        names = ("open", "between", "closed")
        return {n: round(int(c) / total, 3) for n, c in zip(names, counts, strict=True)}

    return {"policy": args.grip_policy, "demos": fractions(demos), "rollouts": fractions(rollouts),
            "rollout_steps": len(commands)}  # fmt: skip


def pose_readout(args: Args, task: str) -> list[dict[str, Any]]:
    from tacvla.data.dataset import ChunkDataset, collate

    results = []
    for recipe in args.pose_policies:
        method, model = load_exported(_policy_dir(args, recipe, task))
        config = model.config
        dataset = ChunkDataset(
            [str(Path(args.heldout_dir) / task)],
            action_horizon=config.action_horizon,
            n_obs_steps=1,
            include_environment_state=True,
            frame_encoder=method.data_frame_encoder(config),
        )
        rng = np.random.default_rng(0)
        picked = rng.choice(len(dataset), min(args.pose_frames, len(dataset)), replace=False)
        batch = collate([dataset[int(i)] for i in picked])
        with torch.no_grad():
            prefix = model.embed_prefix(model.make_observation(batch))
            shape = (len(picked), config.action_horizon, config.max_action_dim)
            time = torch.full((len(picked),), 0.5)  # the prefix does not depend on it
            _, features = model._forward(prefix, torch.zeros(shape), time)
            predicted = model.pose_normalizer.unnormalize(model.pose_head(features))
        truth = torch.as_tensor(batch[keys.ENVIRONMENT_STATE])
        error_cm = (predicted - truth)[:, :3] * 100  # (N, 3) object position
        results.append({
            "policy": recipe,
            "frames": len(picked),
            "rmse_cm_xyz": [round(float(v), 2) for v in error_cm.pow(2).mean(0).sqrt()],
            "truth_std_cm_xyz": [round(float(v), 2) for v in truth[:, :3].std(0) * 100],
            "within_1cm_xy": round(float((error_cm[:, :2].norm(dim=1) < 1).float().mean()), 3),
        })  # fmt: skip
    return results


def main() -> None:
    args = tyro.cli(Args)
    torch.set_num_threads(1)
    result: dict[str, Any] = {"args": dataclasses.asdict(args), "seed_start": SELECTION_SEED_START}
    run = {
        "replay": lambda task: replay(args, task),
        "execute_steps": lambda task: execute_steps(args, task),
        "noise_scale": lambda task: [noise_scale(args, task, r) for r in args.noise_policies],
        "grip_modes": lambda task: grip_modes(args, task),
        "pose_readout": lambda task: pose_readout(args, task),
    }
    unknown = sorted(set(args.probes) - set(run))
    if unknown:
        raise SystemExit(f"unknown probes {unknown}; expected some of {sorted(run)}")
    for task in args.tasks:
        probes = {name: run[name](task) for name in args.probes}
        result[task] = probes
        print(task, probes, flush=True)
    write_result_json(args.out, result)


if __name__ == "__main__":
    main()
