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
- `pose_replay`: the same reading at the held-out demonstrations' own states, from the
  recorded (AV1-decoded) images and from the images the simulator renders when their
  actions are replayed: whether training and evaluation images differ for the model.
- `pose_rollout`: the same reading on the frames where those policies re-plan in their own
  rollouts (validation seeds, zero noise), split by outcome and by contact: whether
  localization survives the states the policy itself drives into.
- `grasp_offsets`: per dataset of `offset_datasets` (each a folder of task datasets), the
  frames per episode and how far (mm, horizontally) the gripper is from the object's
  centre at the first closing command of each episode: where the demonstrations grasp
  (`tacvla collect --perturb-std` data against the benchmark's).
- `expert_offsets`: the scripted expert with its grasp target moved `expert_offsets_mm` along
  x, y or z, on `expert_offset_seeds` validation seeds: how far from the object's centre a
  grasp may land and the task still be solved by what follows it (success, lock opened).
  Reads no policy: it bounds the precision the mechanism demands.
- `controller_lag`: how far the controller's target pose, which every action moves (an
  action's position is a delta of the target, not of the end effector), is from the end
  effector the state reports, per phase of the scripted expert, over `replay_episodes`
  demonstration seeds with the expert's own motion: the part of each recorded action a
  policy that sees one frame cannot observe. Reads no policy.
- `localization`: how precisely the frozen EfficientNet-Lite0 tower's stride-16 cells of
  both cameras locate the object relative to the gripper before the first grasp, read out
  linearly (ridge regression; its penalty chosen on the last fifth of the training
  demonstrations) and scored on the held-out demonstrations (`dp_held_out_dir`): from
  the gripper's position alone (the proprioceptive shortcut), the cells alone, and both,
  per input resolution of `localization_resolutions` (96: what the `full` profile's
  TacVLA reads; larger: the same 96 px frames upsampled, finer cells without new pixels),
  on every pre-grasp frame and on each episode's first (the arm at its start pose, no
  hint). Reads no policy: it bounds what the tower shows.
- `localization_rollout`: the `localization` readouts, fitted on recorded or on
  replay-rendered training frames, scored on held-out demonstrations (recorded and
  rendered) and on a policy's own rollout frames before contact (`rollout_policy`).
- `codec_rollout`: a policy's success with the simulator's frames as rendered and with
  them passed through the recorder's AV1 codec first, as its training frames were.
- `dp_samplers`: a trained Diffusion Policy's open-loop fit (as the benchmark scores it) on
  its training and held-out demonstrations, under each of `samplers` with the same
  weights: what the sampler, not the training, costs the fit.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch
import tyro

from tacvla import keys
from tacvla.data.lerobot_v3 import LeRobotV3Dataset
from tacvla.data.seeds import SELECTION_SEED_START
from tacvla.evaluate.grasp import trace_grasp
from tacvla.evaluate.rollout import run_episode
from tacvla.evaluate.runner import EnvNeeds, TransformedObservations, sim_env
from tacvla.methods import load_exported
from tacvla.pose_readout import PoseReadout
from tacvla.provenance import write_result_json
from tacvla.serve.broker import ActionChunkBroker
from tacvla.sim import make_env
from tacvla.sim.tasks import make_demonstrator

sys.path.insert(0, str(Path(__file__).resolve().parent))
import grasp_trace  # the sibling script's experts

GRIP_BINS = [-1.0, 0.05, 0.55, 1.01]


@dataclasses.dataclass(frozen=True)
class Args:
    out: str = "results/diagnosis/probes.json"
    tasks: tuple[str, ...] = ("tight_shaft", "in_box")
    data_dir: str = "cache/benchmark/full_flow/data"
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
    dp_policy: str = "cache/benchmark/full_flow/train/diffusion_policy/{task}/policy"
    dp_held_out_dir: str = "cache/benchmark/full_flow/validation"
    samplers: tuple[str, ...] = ("ddim:10", "ddpm:10", "ddpm:25", "ddpm:100")
    """scheduler:steps for `dp_samplers`"""
    fit_frames: int = 64
    offset_datasets: tuple[str, ...] = ("cache/benchmark/full_flow/data",)
    """folders of task datasets for `grasp_offsets`"""
    expert_offsets_mm: tuple[float, ...] = (-25.0, -15.0, -10.0, -5.0, 5.0, 10.0, 15.0, 25.0)
    expert_offset_seeds: int = 5
    localization_resolutions: tuple[int, ...] = (96, 192)
    localization_every: int = 2  # every this many pre-grasp frames
    rollout_policy: str = "cache/benchmark/full_flow/train/tacvla/{task}/policy"
    """`localization_rollout`: the policy whose own rollouts give the frames"""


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
    method, model = load_exported(_policy_dir(args, recipe, task))
    policy = method.wrap(model)
    results: dict[str, Any] = {"policy": recipe}
    for scale in args.noise_scales:  # both kinds of flow policy read the scale off their config
        model.config = dataclasses.replace(model.config, sampling_noise_scale=scale)
        results[f"scale={scale}"] = _success(
            policy, method, task, method.execute_steps(model.config), args.episodes
        )
    return results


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


def _first_closing(episode: dict[str, np.ndarray]) -> int | None:
    # The frame of the episode's first closing command (>= the closed bin's 0.55), if any.
    closing = np.nonzero(episode[keys.ACTION][:, 6] >= GRIP_BINS[2])[0]
    return int(closing[0]) if len(closing) else None


def first_grasp_offset(episode: dict[str, np.ndarray]) -> float | None:
    """The gripper's horizontal distance (mm) to the object's centre at the episode's first
    closing command (>= the closed bin's 0.55), or None if it never closes."""
    i = _first_closing(episode)
    if i is None:
        return None
    gripper, obj = episode[keys.STATE][i, :2], episode[keys.ENVIRONMENT_STATE][i, :2]
    return float(np.linalg.norm(gripper - obj) * 1000)


def grasp_offsets(args: Args, task: str) -> dict[str, Any]:
    rows = {}
    for root in args.offset_datasets:
        dataset = LeRobotV3Dataset(Path(root) / task)
        episodes = [dataset.episode(i) for i in range(dataset.num_episodes)]
        found = [first_grasp_offset(e) for e in episodes]
        offsets = np.array([o for o in found if o is not None])
        rows[root] = {
            "episodes": len(episodes),
            "frames_per_episode": round(float(np.mean([len(e[keys.ACTION]) for e in episodes])), 1),
            "never_closed": sum(o is None for o in found),
            "offset_mm": {
                "median": round(float(np.median(offsets)), 1),
                "p90": round(float(np.percentile(offsets, 90)), 1),
                "max": round(float(offsets.max()), 1),
            },
        }
    return rows


def expert_offsets(args: Args, task: str) -> dict[str, Any]:
    seeds = range(SELECTION_SEED_START, SELECTION_SEED_START + args.expert_offset_seeds)
    rows: dict[str, Any] = {}
    for axis, name in enumerate("xyz"):
        for offset_mm in (0.0, *args.expert_offsets_mm):
            offset = np.zeros(3)
            offset[axis] = offset_mm / 1000
            traces = []
            for seed in seeds:
                env = make_env(task, image_size=32)
                traces.append(trace_grasp(env, grasp_trace._expert(env, seed, offset).act, seed))
                env.close()
            held = [t for t in traces if t.held]
            rows.setdefault(name, {})[f"{offset_mm:g}"] = {
                "successes": sum(bool(t.success) for t in traces),
                "unlocked": sum(bool(t.unlocked > 0) for t in traces),
                "held": len(held),
                "episodes": len(traces),
                # where the first hold landed, mm (median over the episodes that held)
                "grasp_xy_mm": _median_mm([t.grasp_xy for t in held]),
                "grasp_dz_mm": _median_mm([t.grasp_dz for t in held]),
            }
    return rows


def controller_lag(args: Args, task: str) -> dict[str, Any]:
    env = make_env(task, image_size=32)
    robot, expert = env.unwrapped, make_demonstrator(env)
    lag_mm: dict[str, list[float]] = {}
    for seed in range(args.replay_episodes):  # demonstration seeds
        observation, _ = env.reset(seed=seed)
        expert.reset(seed)
        done = False
        while not done:
            lag = np.linalg.norm(robot.target_pos - robot.ee_pos()) * 1000
            lag_mm.setdefault(expert.phase, []).append(float(lag))
            observation, _, terminated, truncated, _ = env.step(expert.act(observation))
            done = terminated or truncated
    env.close()
    return {
        phase: {
            "steps": len(values),
            "median_mm": round(float(np.median(values)), 1),
            "p90_mm": round(float(np.percentile(values, 90)), 1),
        }
        for phase, values in lag_mm.items()
    }


def _median_mm(values: list[float]) -> float | None:
    return round(float(np.median(values)) * 1000, 1) if values else None


def _predicted_pose(model: Any, batch: dict[str, Any]) -> torch.Tensor:
    # (B, 9): the auxiliary pose head's reading of the object pose from a batch of frames.
    with torch.no_grad():
        prefix = model.embed_prefix(model.make_observation(batch))
        batch_size = prefix.tokens.shape[0]
        shape = (batch_size, model.config.action_horizon, model.config.max_action_dim)
        time = torch.full((batch_size,), 0.5)  # the prefix does not depend on it
        _, features = model._forward(prefix, torch.zeros(shape), time)
        return model.pose_normalizer.unnormalize(model.pose_head(features))


def _frame_batch(observation: dict[str, Any]) -> dict[str, Any]:
    # One env observation as a batch of one, without the privileged pose it carries here.
    batch = {k: np.asarray(v)[None] for k, v in observation.items()
             if k not in (keys.PROMPT, keys.ENVIRONMENT_STATE)}  # fmt: skip
    batch[keys.PROMPT] = [observation[keys.PROMPT]]
    return batch


def _pose_errors(
    predicted: torch.Tensor, truth: torch.Tensor, gripper: torch.Tensor | None = None
) -> dict[str, Any]:
    # Object-position errors in cm. With `gripper` (N, 3) positions: the per-axis correlation
    # of the error with the gripper's offset from the object, high when the reading follows
    # the arm (which approaches the object in every demonstration) rather than the object.
    def cm(values: torch.Tensor) -> list[float]:
        return [round(float(v), 2) for v in values * 100]

    error = (predicted - truth)[:, :3]  # (N, 3) object position
    errors = {
        "frames": len(truth),
        "rmse_cm_xyz": cm(error.pow(2).mean(0).sqrt()),
        "truth_std_cm_xyz": cm(truth[:, :3].std(0)),
        "predicted_std_cm_xyz": cm(predicted[:, :3].std(0)),
        "within_1cm_xy": round(float((error[:, :2].norm(dim=1) < 0.01).float().mean()), 3),
    }
    if gripper is not None:
        offset = gripper - truth[:, :3]
        errors["error_vs_gripper_offset_corr_xyz"] = [
            round(float(torch.corrcoef(torch.stack([error[:, i], offset[:, i]]))[0, 1]), 2)
            for i in range(3)
        ]
    return errors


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
        truth = torch.as_tensor(batch[keys.ENVIRONMENT_STATE])
        predicted = _predicted_pose(model, batch)
        # How far the reading moves when only the proprioceptive gripper position moves
        # (1 cm along each axis, images unchanged), on frames before the pad touches (the
        # object rests, so the truth does not move): 0 if it reads the object off the images,
        # 1 if off the arm's state.
        free = ~model.contact_detector(torch.as_tensor(batch[keys.TACTILE]))[0]
        sensitivity = []
        for axis in range(3):
            shifted = {**batch, keys.STATE: np.array(batch[keys.STATE], copy=True)}
            shifted[keys.STATE][:, axis] += 0.01
            moved = _predicted_pose(model, shifted)[:, axis] - predicted[:, axis]
            sensitivity.append(round(float(moved[free].mean() / 0.01), 2))
        results.append({"policy": recipe, **_pose_errors(predicted, truth),
                        "contact_free_frames": int(free.sum()),
                        "state_sensitivity_xyz": sensitivity})  # fmt: skip
    return results


def pose_replay(args: Args, task: str) -> list[dict[str, Any]]:
    """The pose head's reading at the very states of held-out demonstrations, from two
    images of each: the recorded one (AV1-decoded, as every training frame) and the one the
    simulator renders when the demonstration's actions are replayed from its seed (as the
    policy sees at evaluation). Same states, same model: any gap is the images'."""
    dataset = LeRobotV3Dataset(Path(args.heldout_dir) / task)
    actions = dataset.frames()[keys.ACTION]
    results = []
    for recipe in args.pose_policies:
        _, model = load_exported(_policy_dir(args, recipe, task))
        cameras = model.config.cameras
        recorded, rendered, truth, pixel_gap = [], [], [], []
        for index in range(dataset.num_episodes):
            start, stop = dataset.episode_range(index)
            decoded = {c: dataset.episode_video(keys.image_key(c), index) for c in cameras}
            env = make_env(task, image_size=96, privileged=True)
            obs, _ = env.reset(seed=int(dataset.episodes[index]["tacvla/seed"]))
            for t, action in enumerate(actions[start:stop]):
                if t % 3 == 0:
                    raw = _frame_batch(obs)
                    video = {**raw, **{keys.image_key(c): decoded[c][t][None] for c in cameras}}
                    rendered.append(_predicted_pose(model, raw)[0])
                    recorded.append(_predicted_pose(model, video)[0])
                    truth.append(obs[keys.ENVIRONMENT_STATE])
                    for key in map(keys.image_key, cameras):
                        pixel_gap.append(np.abs(raw[key].astype(float) - video[key]).mean())
                obs, *_ = env.step(action)
            env.close()
        target = torch.as_tensor(np.stack(truth))
        results.append({
            "policy": recipe,
            "mean_abs_pixel_gap": round(float(np.mean(pixel_gap)), 2),
            "recorded_images": _pose_errors(torch.stack(recorded), target),
            "rendered_images": _pose_errors(torch.stack(rendered), target),
        })  # fmt: skip
    return results


def _read_pose(model: Any, into: list, observation: dict[str, Any], step: dict[str, Any]) -> None:
    # A rollout hook: at each re-planning frame, (gate open, the head's pose, the true pose,
    # the gripper's position).
    if step["chunk_step"] == 0:
        predicted = _predicted_pose(model, _frame_batch(observation))[0]
        truth = observation[keys.ENVIRONMENT_STATE]
        into.append((bool(step["contact"]), predicted, truth, observation[keys.STATE][:3]))


def pose_rollout(args: Args, task: str) -> list[dict[str, Any]]:
    """The pose head's reading on the frames of the policy's own rollouts (validation seeds,
    sampled from zero noise, as the recipes were measured), where the policy re-plans: does
    localization that holds on held-out demonstrations hold off the demonstrations' states?
    Split by the episode's outcome and by whether the pad touches."""
    results = []
    for recipe in args.pose_policies:
        method, model = load_exported(_policy_dir(args, recipe, task))
        model.config = model.config.replace(sampling_noise_scale=0.0)
        policy = method.wrap(model)
        env, prompt = sim_env(task, "nominal", 96, EnvNeeds(environment_state=True))
        frames: list[tuple[bool, bool, torch.Tensor, np.ndarray, np.ndarray]] = []
        outcomes = []
        for seed in range(SELECTION_SEED_START, SELECTION_SEED_START + args.episodes):
            episode: list[tuple[bool, torch.Tensor, np.ndarray, np.ndarray]] = []
            record = run_episode(policy, env, seed, method.execute_steps(model.config), prompt,
                                 on_step=functools.partial(_read_pose, model, episode))  # fmt: skip
            outcomes.append(bool(record["success"]))
            frames += [(record["success"], *frame) for frame in episode]
        env.close()
        splits: dict[str, Any] = {"policy": recipe, "successes": sum(outcomes),
                                  "episodes": len(outcomes)}  # fmt: skip
        for name, keep in (
            ("all", lambda f: True),
            ("succeeded", lambda f: f[0]),
            ("failed", lambda f: not f[0]),
            ("no_contact", lambda f: not f[1]),
            ("contact", lambda f: f[1]),
        ):
            chosen = [f for f in frames if keep(f)]
            if len(chosen) > 1:
                predicted = torch.stack([f[2] for f in chosen])
                truth = torch.as_tensor(np.stack([f[3] for f in chosen]))
                gripper = torch.as_tensor(np.stack([f[4] for f in chosen]))
                splits[name] = _pose_errors(predicted, truth, gripper)
        results.append(splits)
    return results


def _pre_grasp_frames(root: Path, every: int, task: str | None = None) -> dict[str, np.ndarray]:
    # Every `every`-th frame before each episode's first closing command, with its episode.
    # Given `task`, the images are the ones the simulator renders when each episode's
    # actions are replayed from its seed (what a policy sees in evaluation), not the
    # recorded AV1-decoded ones (what it trains on): the same states either way.
    dataset = LeRobotV3Dataset(root)
    parts: dict[str, list[np.ndarray]] = {}
    for index in range(dataset.num_episodes):
        episode = dataset.episode(index)
        closing = _first_closing(episode)
        rows = np.arange(len(episode[keys.ACTION]) if closing is None else closing)[::every]
        obj, gripper = episode[keys.ENVIRONMENT_STATE][rows, :3], episode[keys.STATE][rows, :3]
        images = {
            "front": episode[keys.FRONT_IMAGE][rows],
            "wrist": episode[keys.WRIST_IMAGE][rows],
        }
        if task is not None:
            images = _replayed_images(task, int(dataset.episodes[index]["tacvla/seed"]),
                                      episode[keys.ACTION], rows)  # fmt: skip
        found = {
            **images,
            "gripper": gripper,
            "object": obj,
            "target": obj - gripper,
            "episode": np.full(len(rows), index),
        }
        for key, value in found.items():
            parts.setdefault(key, []).append(value)
    return {key: np.concatenate(value) for key, value in parts.items()}


def _replayed_images(
    task: str, seed: int, actions: np.ndarray, rows: np.ndarray
) -> dict[str, np.ndarray]:
    # The rendered front and wrist images at `rows` of `actions` replayed from `seed`.
    env = make_env(task, image_size=96)
    obs, _ = env.reset(seed=seed)
    images: dict[str, list[np.ndarray]] = {"front": [], "wrist": []}
    for t in range(int(rows[-1]) + 1 if len(rows) else 0):
        if t in rows:
            images["front"].append(obs[keys.FRONT_IMAGE])
            images["wrist"].append(obs[keys.WRIST_IMAGE])
        obs, *_ = env.step(actions[t])
    env.close()
    return {camera: np.stack(frames) for camera, frames in images.items()}


def _cell_features(cnn: Any, frames: dict[str, np.ndarray], resolution: int) -> np.ndarray:
    # The frozen tower's stride-16 cells of both cameras, flattened side by side per frame.
    from tacvla.model.preprocess import resize_with_pad

    cells = []
    with torch.no_grad():
        for camera in ("front", "wrist"):
            for batch in np.array_split(frames[camera], max(1, len(frames[camera]) // 64)):
                pixels = resize_with_pad(torch.from_numpy(np.array(batch)), resolution)
                cells.append(cnn.features(pixels).flatten(1).numpy())
    per_camera = np.concatenate(cells).reshape(2, len(frames["target"]), -1)
    return np.concatenate([per_camera[0], per_camera[1]], axis=1)


def localization(args: Args, task: str) -> dict[str, Any]:
    from tacvla.model.efficientnet_lite import load_efficientnet_lite0

    cnn = load_efficientnet_lite0().eval()
    train = _pre_grasp_frames(Path(args.data_dir) / task, args.localization_every)
    held = _pre_grasp_frames(Path(args.dp_held_out_dir) / task, args.localization_every)
    result: dict[str, Any] = {
        "frames": {"train": len(train["target"]), "held_out": len(held["target"])},
        "target_spread_cm": np.round(held["target"].std(0) * 100, 2).tolist(),
        "gripper only": _readout(train["gripper"], train, held["gripper"], held),
    }
    for resolution in args.localization_resolutions:
        cells = _cell_features(cnn, train, resolution)
        cells_held = _cell_features(cnn, held, resolution)
        result[f"{resolution}px"] = {
            "cells_per_image": (resolution // 16) ** 2,
            "cells only": _readout(cells, train, cells_held, held),
            "cells + gripper": _readout(
                np.concatenate([cells, train["gripper"]], axis=1),
                train,
                np.concatenate([cells_held, held["gripper"]], axis=1),
                held,
            ),
        }
    return result


def _rollout_pre_contact_frames(args: Args, task: str) -> dict[str, np.ndarray]:
    # Every `localization_every`-th frame of the rollout policy's own episodes (validation
    # seeds) before their first contact, in `_pre_grasp_frames`'s layout, with each
    # frame's episode outcome.
    method, model = load_exported(Path(args.rollout_policy.format(task=task)))
    policy = method.wrap(model)
    env, prompt = sim_env(task, "nominal", 96, EnvNeeds(environment_state=True))
    parts: dict[str, list[Any]] = {}
    episode = {"touched": False, "step": 0}

    def keep(index: int, observation: dict[str, Any], step: dict[str, Any]) -> None:
        episode["touched"] = episode["touched"] or bool(step["contact"])
        episode["step"] += 1
        if episode["touched"] or (episode["step"] - 1) % args.localization_every:
            return
        gripper = np.asarray(observation[keys.STATE][:3])
        obj = np.asarray(observation[keys.ENVIRONMENT_STATE][:3])
        found = {
            "front": observation[keys.FRONT_IMAGE],
            "wrist": observation[keys.WRIST_IMAGE],
            "gripper": gripper,
            "object": obj,
            "target": obj - gripper,
            "episode": index,
        }
        for key, value in found.items():
            parts.setdefault(key, []).append(value)

    outcomes = []
    for index in range(args.episodes):
        episode.update(touched=False, step=0)
        start = len(parts.get("episode", []))
        record = run_episode(policy, env, SELECTION_SEED_START + index,
                             method.execute_steps(model.config), prompt,
                             on_step=functools.partial(keep, index))  # fmt: skip
        outcomes += [bool(record["success"])] * (len(parts.get("episode", [])) - start)
    env.close()
    frames = {key: np.stack(value) for key, value in parts.items()}
    frames["succeeded"] = np.array(outcomes)
    return frames


def localization_rollout(args: Args, task: str) -> dict[str, Any]:
    """The `localization` readouts (96 px cells only, or the gripper's position only),
    fitted on the training demonstrations' recorded frames (what the policies train on) or
    on the same states rendered by replaying them (the images evaluation sees, not
    AV1-decoded), and scored on three sets of pre-contact frames: the held-out
    demonstrations' recorded frames, the same states rendered, and the frames a policy's
    own rollouts reach. Two targets: the object-minus-gripper offset, and the object's
    position (its error then is the offset's, the gripper being known). Does the frozen
    tower still show the object off the demonstrated path, or does a readout of it follow
    the arm, and what do the recorded frames' codec artefacts cost?"""
    from tacvla.model.efficientnet_lite import load_efficientnet_lite0

    cnn = load_efficientnet_lite0().eval()
    train_root, held_root = Path(args.data_dir) / task, Path(args.dp_held_out_dir) / task
    every = args.localization_every
    splits = {
        "train": _pre_grasp_frames(train_root, every),
        "train_rendered": _pre_grasp_frames(train_root, every, task),
        "held_out": _pre_grasp_frames(held_root, every),
        "held_out_rendered": _pre_grasp_frames(held_root, every, task),
        "rollout": _rollout_pre_contact_frames(args, task),
    }
    rollout = splits["rollout"]
    result: dict[str, Any] = {
        "policy": args.rollout_policy.format(task=task),
        "episodes": args.episodes,
        "successes": len(set(rollout["episode"][rollout["succeeded"]])),
        "frames": {name: len(split["target"]) for name, split in splits.items()},
        "rollout_offset_spread_cm": np.round(rollout["target"].std(0) * 100, 2).tolist(),
    }
    cells = {name: _cell_features(cnn, split, 96) for name, split in splits.items()}
    gripper = {name: split["gripper"] for name, split in splits.items()}
    scored = ("held_out", "held_out_rendered", "rollout")
    for name, x, target, fitted_on in (
        ("cells -> offset", cells, "target", "train"),
        ("cells -> object", cells, "object", "train"),
        ("cells -> offset, fitted on rendered frames", cells, "target", "train_rendered"),
        ("cells -> object, fitted on rendered frames", cells, "object", "train_rendered"),
        ("gripper -> offset", gripper, "target", "train"),
    ):
        fit = splits[fitted_on]
        readout = PoseReadout.fit(x[fitted_on], fit[target], fit["episode"])
        result[name] = {
            split: _scored(
                readout(x[split]) - splits[split][target],
                splits[split]["episode"],
                splits[split]["target"],
            )
            for split in scored
        }
    return result


class _CodecFrames(TransformedObservations):
    """`env` with its camera frames passed through the recorder's codec (LeRobot's AV1,
    `tacvla.data.video.VideoEncoding()`) before the policy sees them, each as a one-frame
    video: a keyframe, as every other recorded frame is at GOP 2. Evaluation with the
    training images' artefacts."""

    def __init__(self, env: Any, scratch: Path) -> None:
        super().__init__(env)
        self.scratch = scratch

    def transform(self, obs: dict[str, Any]) -> dict[str, Any]:
        from tacvla.data.video import decode_video, encode_video

        coded = dict(obs)
        for key in (keys.FRONT_IMAGE, keys.WRIST_IMAGE):
            encode_video(np.asarray(obs[key])[None], self.scratch, keys.FPS)
            coded[key] = decode_video(self.scratch)[0][0]
        return coded


def codec_rollout(args: Args, task: str) -> dict[str, Any]:
    """A policy's success on validation seeds with the simulator's frames as rendered (as
    evaluation runs) and with the same frames passed through the recorder's AV1 codec (as
    its training frames were): what the codec's difference between the two costs."""
    import tempfile

    method, model = load_exported(Path(args.rollout_policy.format(task=task)))
    policy = method.wrap(model)
    needs = EnvNeeds(method.point_cloud, method.environment_state)
    seeds = range(SELECTION_SEED_START, SELECTION_SEED_START + args.episodes)
    result: dict[str, Any] = {"policy": args.rollout_policy.format(task=task)}
    with tempfile.TemporaryDirectory() as scratch:
        k = method.execute_steps(model.config)
        for frames in ("rendered", "codec"):
            env, prompt = sim_env(task, "nominal", 96, needs)
            if frames == "codec":
                env = _CodecFrames(env, Path(scratch) / "frame.mp4")
            wins = [bool(run_episode(policy, env, seed, k, prompt)["success"]) for seed in seeds]
            env.close()
            result[frames] = {"successes": sum(wins), "episodes": len(wins), "won": wins}
    return result


def _scored(
    errors: np.ndarray, episode: np.ndarray, truth: np.ndarray | None = None
) -> dict[str, Any]:
    # Median error (cm) and share within 1 cm, on every frame and on each episode's first
    # (the arm at its start pose, so it cannot point at the object); given the true
    # offsets, also how the error follows them per axis (near 1: the readout follows the arm).
    distance = np.linalg.norm(errors, axis=1) * 100
    first = np.r_[True, np.diff(episode) != 0]
    scores: dict[str, Any] = {
        "median_cm": round(float(np.median(distance)), 2),
        "within_1cm": round(float((distance < 1).mean()), 3),
        "first_frames_median_cm": round(float(np.median(distance[first])), 2),
        "first_frames_within_1cm": round(float((distance[first] < 1).mean()), 3),
    }
    if truth is not None:
        scores["error_vs_offset_corr_xyz"] = [
            round(float(np.corrcoef(-errors[:, i], truth[:, i])[0, 1]), 2) for i in range(3)
        ]
    return scores


def _readout(
    x: np.ndarray, train: dict[str, np.ndarray], x_held: np.ndarray, held: dict[str, np.ndarray]
) -> dict[str, Any]:
    # A ridge readout of the offset (`PoseReadout`) fitted on the training frames, scored on
    # the held-out ones.
    readout = PoseReadout.fit(x, train["target"], train["episode"])
    return _scored(readout(x_held) - held["target"], held["episode"])


def with_sampler(model: Any, sampler: str) -> Any:
    """A diffusion baseline `model` sampling with `sampler` ("ddpm:10": scheduler:steps);
    its weights are untouched (training noise is the same for both schedulers)."""
    from tacvla.baselines.diffusion_head import make_scheduler

    scheduler, steps = sampler.split(":")
    head = model.head
    head.noise_config = dataclasses.replace(
        head.noise_config, scheduler=scheduler, inference_steps=int(steps)
    )
    head.scheduler = make_scheduler(head.noise_config)
    return model


def dp_samplers(args: Args, task: str) -> dict[str, Any]:
    from tacvla.evaluate.open_loop import method_open_loop_fit

    policy = args.dp_policy.format(task=task)
    scores: dict[str, Any] = {"policy": policy}
    for sampler in args.samplers:
        method, model = load_exported(policy)
        with_sampler(model, sampler)
        scores[sampler] = {
            split: round(method_open_loop_fit(method, model, root, frames=args.fit_frames).mean, 3)
            for split, root in (
                ("train", Path(args.data_dir) / task),
                ("held_out", Path(args.dp_held_out_dir) / task),
            )
        }
    return scores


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
        "pose_rollout": lambda task: pose_rollout(args, task),
        "pose_replay": lambda task: pose_replay(args, task),
        "dp_samplers": lambda task: dp_samplers(args, task),
        "grasp_offsets": lambda task: grasp_offsets(args, task),
        "expert_offsets": lambda task: expert_offsets(args, task),
        "controller_lag": lambda task: controller_lag(args, task),
        "localization": lambda task: localization(args, task),
        "localization_rollout": lambda task: localization_rollout(args, task),
        "codec_rollout": lambda task: codec_rollout(args, task),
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
