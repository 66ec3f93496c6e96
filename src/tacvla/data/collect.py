"""`tacvla collect`: record scripted-expert demonstrations from the simulator as a LeRobot
v3.0 dataset.

    tacvla collect --task tight_shaft --episodes 50 --out cache/data/tight_shaft

Attempt k runs seed `seed_start + k` (demonstration seeds stay below
`seeds.EVAL_SEED_START`). Episodes where the expert fails are dropped and counted. Each saved
episode's seed is kept in its episode row (`tacvla/seed`), so re-running with the same
`--out` continues from the seed after the last saved one: an interrupted and resumed run
records the same dataset as an uninterrupted one. `meta/info.json` records the pad's contact
rule (`"tacvla": {"contact_rule": ...}`), which training reads into the model.

`--perturb-std S` records DART-style data instead (Laskey et al. 2017; beyond the paper:
the `full_dart` benchmark profile's demonstrations, not `full`'s): during the expert's
free-space moves (`Demonstrator.free_motion`) with nothing held, the executed action's
position delta gets N(0, S^2) noise per step and axis, the recorded action stays the
expert's, and info.json says so (`executed_action_noise_std`). `--grasp-perturb-std G` does
the same during the expert's descent onto the object and its grasp, until both pads hold
it (`Demonstrator.closing_in`; `grasp_action_noise_std`), so that the demonstrations hold
the object off its centre too and show what the expert does from there.

`--disturb-fraction F` (in-box only; beyond the paper) runs a fraction F of the attempts,
drawn per seed, under the human-disturbance condition: once lifting begins the object is put
back in the box at a new place, and the expert, finding its hand empty, grasps it again.
Each episode row says whether it was disturbed (`tacvla/disturbed`), info.json the fraction.
"""

from __future__ import annotations

import errno
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import tyro
from tqdm import tqdm

from tacvla import keys
from tacvla.contact_rule import ContactRule
from tacvla.data.lerobot_v3 import LeRobotV3Dataset, LeRobotV3Writer
from tacvla.data.seeds import DEMO_SEED_START, check_demo_seed
from tacvla.data.video import LOSSLESS_VIDEO
from tacvla.threads import ThreadLimits, limit_process_threads

PERTURB_KEY = "executed_action_noise_std"  # info.json, under INFO_KEY: DART-style data
GRASP_PERTURB_KEY = "grasp_action_noise_std"  # info.json, under INFO_KEY: ... on the grasp
LOSSLESS_KEY = "lossless_video"  # info.json, under INFO_KEY: cameras stored exactly
DISTURB_KEY = "disturbed_fraction"  # info.json, under INFO_KEY: recovery demonstrations
POSITION_STEPS_KEY = "position_steps"  # info.json, under INFO_KEY: steps from the hand
PERTURB_STREAM = 7  # the perturbation's random stream per seed: np.random.default_rng([seed, 7])
DISTURB_STREAM = 8  # whether a seed's attempt is disturbed: np.random.default_rng([seed, 8])
SEED_COLUMN = "tacvla/seed"  # extra episode-row column: the seed the episode was reset with
DISTURBED_COLUMN = "tacvla/disturbed"  # extra episode-row column with --disturb-fraction
ROBOT_TYPE = "panda"
INFO_KEY = "tacvla"  # our namespace in meta/info.json: {"contact_rule": {...}}


def dataset_info(
    rule: ContactRule,
    perturb_std: float = 0.0,
    lossless_video: bool = False,
    grasp_perturb_std: float = 0.0,
    disturb_fraction: float = 0.0,
    position_steps: str = "target",
) -> dict[str, Any]:
    """Our info.json entry of a dataset: the pad's contact rule, the executed actions'
    perturbations and the disturbed fraction when there are any, whether the cameras are
    stored losslessly, and where its position actions start when not at the target."""
    entry: dict[str, Any] = {"contact_rule": rule.as_dict()}
    if perturb_std > 0:
        entry[PERTURB_KEY] = perturb_std
    if grasp_perturb_std > 0:
        entry[GRASP_PERTURB_KEY] = grasp_perturb_std
    if disturb_fraction > 0:
        entry[DISTURB_KEY] = disturb_fraction
    if lossless_video:
        entry[LOSSLESS_KEY] = True
    if position_steps != "target":
        entry[POSITION_STEPS_KEY] = position_steps
    return {INFO_KEY: entry}


def recorded_contact_rule(info: Mapping[str, Any]) -> ContactRule | None:
    """The contact rule a dataset's info.json records; None for datasets recorded without
    one (before `tacvla collect` wrote it, or by another recorder)."""
    values = info.get(INFO_KEY, {}).get("contact_rule")
    return None if values is None else ContactRule.from_dict(values)


def recorded_position_steps(info: Mapping[str, Any]) -> str:
    """Where a dataset's position actions start (`tacvla.sim.env.POSITION_STEPS`): the
    controller's target unless its info.json records otherwise (as every recorder but
    `tacvla collect --position-steps hand` did)."""
    return str(info.get(INFO_KEY, {}).get(POSITION_STEPS_KEY, "target"))


@dataclass(frozen=True)
class CollectConfig:
    """Record scripted demonstrations of one simulated task."""

    task: str  # one of tacvla.sim.TASKS
    episodes: int  # successful episodes wanted in the dataset (existing ones count)
    out: Path  # dataset folder; an existing one is resumed
    seed_start: int = DEMO_SEED_START  # seed of the first attempt
    image_size: int = 96
    point_cloud: bool = False  # also record observation.point_cloud (512, 3) for DP3
    max_failures: int = 100  # give up after this many failed attempts in one run
    # DART-style data (Laskey et al. 2017; beyond the paper, the `full_dart` profile's demos):
    # m per step of Gaussian noise on the executed position delta during the expert's
    # free-space moves with nothing held, never on the recorded action. The closed-loop
    # expert corrects it the next step, so the episodes show the way back from states off
    # the demonstrated path; its precise moves (descend, grasp, extract) stay unperturbed.
    perturb_std: float = 0.0
    # The same, m per step, during the expert's descent onto the object and its grasp until
    # both pads hold it: the grasp then lands off the object's centre by about this much, and
    # the episode shows the expert's mechanism and carry from there.
    grasp_perturb_std: float = 0.0
    # Store the cameras losslessly (`tacvla.data.video.LOSSLESS_VIDEO`) instead of in
    # LeRobot's AV1: the frames a policy trains on are then the frames the simulator
    # renders for it at evaluation.
    lossless_video: bool = False
    # In-box only (beyond the paper): this fraction of the attempts, drawn per seed, runs
    # under the human-disturbance condition (the object put back in the box at a new place
    # once lifting begins), so that the demonstrations show the expert finding its hand
    # empty and grasping again.
    disturb_fraction: float = 0.0
    # Where each position action starts (`tacvla.sim.env.POSITION_STEPS`; beyond the paper):
    # "target", the controller's target pose, or "hand", the hand's measured position. A
    # policy must be evaluated stepping as its demonstrations did.
    position_steps: str = "target"


@dataclass(frozen=True)
class CollectReport:
    saved: int  # episodes saved by this run
    failed: int  # failed attempts in this run (dropped)
    total_episodes: int  # episodes in the dataset now
    seconds_per_episode: float  # wall time per attempt in this run
    next_seed: int


def dataset_features(
    observation: dict[str, Any],
    action_dim: int,
    state_names: list[str] | None = None,
    action_names: list[str] | None = None,
    point_cloud: bool = False,
    environment_state_names: list[str] | None = None,
) -> dict[str, dict[str, Any]]:
    """LeRobot features for our frames, shaped after one simulator observation (with
    `keys.ENVIRONMENT_STATE` when the observation carries it)."""
    features: dict[str, dict[str, Any]] = {
        key: {
            "dtype": "video",
            "shape": list(observation[key].shape),
            "names": ["height", "width", "channels"],
        }
        for key in keys.IMAGE_KEYS
    }
    state_dim = observation[keys.STATE].shape[0]
    features[keys.STATE] = {"dtype": "float32", "shape": [state_dim], "names": state_names}
    features[keys.TACTILE] = {
        "dtype": "float32",
        "shape": list(keys.TACTILE_SHAPE),
        "names": ["rows", "columns"],
    }
    if point_cloud:
        num_points = observation[keys.POINT_CLOUD].shape[0]
        features[keys.POINT_CLOUD] = {
            "dtype": "float32",
            "shape": [num_points, 3],
            "names": ["points", "xyz"],
        }
    if keys.ENVIRONMENT_STATE in observation:
        features[keys.ENVIRONMENT_STATE] = {
            "dtype": "float32",
            "shape": list(observation[keys.ENVIRONMENT_STATE].shape),
            "names": environment_state_names,
        }
    features[keys.ACTION] = {"dtype": "float32", "shape": [action_dim], "names": action_names}
    return features


def _next_seed(out: Path, prompt: str, seed_start: int, config: CollectConfig) -> int:
    if not (out / "meta" / "info.json").exists():
        return seed_start
    existing = LeRobotV3Dataset(out)
    if existing.tasks and existing.tasks != [prompt]:
        raise ValueError(f"{out} holds {existing.tasks}, not this task's prompt {prompt!r}")
    recorded = existing.info.get(INFO_KEY, {})
    for flag, key, default, wanted in (
        ("--perturb-std", PERTURB_KEY, 0.0, config.perturb_std),
        ("--grasp-perturb-std", GRASP_PERTURB_KEY, 0.0, config.grasp_perturb_std),
        ("--lossless-video", LOSSLESS_KEY, False, config.lossless_video),
        ("--disturb-fraction", DISTURB_KEY, 0.0, config.disturb_fraction),
        ("--position-steps", POSITION_STEPS_KEY, "target", config.position_steps),
    ):
        if existing.episodes and recorded.get(key, default) != wanted:
            raise ValueError(
                f"{out} was recorded with {flag} {recorded.get(key, default)}, not {wanted}: "
                "one dataset holds one kind of demonstration"
            )
    if not existing.episodes:
        return seed_start
    if SEED_COLUMN not in existing.episodes[-1]:
        raise ValueError(f"{out} was not recorded by tacvla collect (no {SEED_COLUMN!r} column)")
    return int(existing.episodes[-1][SEED_COLUMN]) + 1


def _perturbation(config: CollectConfig, expert: Any, holding: bool) -> float:
    """The noise std (m) on the executed position of the expert's last action: 0 while the
    object is held and outside the perturbed moves."""
    if holding:
        return 0.0
    if expert.free_motion and config.perturb_std > 0:
        return config.perturb_std
    return config.grasp_perturb_std if expert.closing_in else 0.0


def _disturbed(seed: int, fraction: float) -> bool:
    """Whether the attempt with this seed runs under the human disturbance."""
    return fraction > 0 and bool(np.random.default_rng([seed, DISTURB_STREAM]).random() < fraction)


def collect(config: CollectConfig, sim: ModuleType | None = None) -> CollectReport:
    """Run the expert until `config.out` holds `config.episodes` successful episodes.
    `sim` provides make_env / make_demonstrator / TASKS / STATE_NAMES / ACTION_NAMES
    (default: `tacvla.sim`)."""
    if sim is None:
        import tacvla.sim

        sim = tacvla.sim
    if config.task not in sim.TASKS:
        raise ValueError(f"task: expected one of {sorted(sim.TASKS)}, got {config.task!r}")
    prompt = sim.TASKS[config.task].prompt
    # Before the env's renderer starts: numpy's BLAS and the renderer single-threaded (the
    # controller's tiny solves and 96 px frames gain nothing from threads and lose much
    # when the cores are shared; `tacvla.threads`). torch keeps its setting.
    limit_process_threads(ThreadLimits(torch=None))
    for name in ("perturb_std", "grasp_perturb_std"):
        if getattr(config, name) < 0:
            raise ValueError(f"{name}: expected >= 0 m, got {getattr(config, name)}")
    if not 0 <= config.disturb_fraction <= 1:
        raise ValueError(f"disturb_fraction: expected in [0, 1], got {config.disturb_fraction}")
    seed = _next_seed(config.out, prompt, check_demo_seed(config.seed_start), config)
    # The object's pose is recorded too (a few bytes per frame): diagnostic policies read it;
    # no benchmarked method does.
    env = sim.make_env(
        config.task,
        image_size=config.image_size,
        point_cloud=config.point_cloud,
        privileged=True,
        position_steps=config.position_steps,
    )
    experts = {False: (env, sim.make_demonstrator(env))}
    if config.disturb_fraction > 0:  # raises for a task without the disturbance
        disturbed = sim.make_env(
            config.task,
            image_size=config.image_size,
            point_cloud=config.point_cloud,
            privileged=True,
            condition="human_disturbance",
            position_steps=config.position_steps,
        )
        experts[True] = (disturbed, sim.make_demonstrator(disturbed))
    observation, _ = env.reset(seed=seed)
    features = dataset_features(
        observation,
        env.action_space.shape[0],
        list(sim.STATE_NAMES),
        list(sim.ACTION_NAMES),
        config.point_cloud,
        list(getattr(sim, "ENVIRONMENT_STATE_NAMES", ())) or None,
    )
    feature_keys = [key for key in features if key != keys.ACTION]
    low, high = env.action_space.low, env.action_space.high
    saved = failed = 0
    started = time.perf_counter()
    with LeRobotV3Writer(
        config.out,
        keys.FPS,
        features,
        ROBOT_TYPE,
        video=LOSSLESS_VIDEO if config.lossless_video else None,
        extra_info=dataset_info(
            env.contact_rule,
            config.perturb_std,
            config.lossless_video,
            config.grasp_perturb_std,
            config.disturb_fraction,
            config.position_steps,
        ),
    ) as writer:
        progress = tqdm(
            total=config.episodes, initial=min(writer.num_episodes, config.episodes),
            desc=f"collect {config.task}", unit="episode",
        )  # fmt: skip
        while writer.num_episodes < config.episodes:
            if failed >= config.max_failures:
                raise RuntimeError(
                    f"{config.task}: the expert failed {failed} times (last seed {seed - 1}); "
                    f"{writer.num_episodes} of {config.episodes} episodes recorded"
                )
            check_demo_seed(seed)
            env, expert = experts[_disturbed(seed, config.disturb_fraction)]
            if saved + failed > 0 or env is not experts[False][0]:
                observation, _ = env.reset(seed=seed)
            expert.reset(seed=seed)
            noise = np.random.default_rng([seed, PERTURB_STREAM])
            done, info = False, {}
            while not done:
                action = np.asarray(expert.act(observation), dtype=np.float32)
                writer.add_frame({**{k: observation[k] for k in feature_keys}, keys.ACTION: action})
                executed = action
                std = _perturbation(config, expert, env.unwrapped.object_in_hand())
                if std > 0:
                    executed = action.copy()
                    executed[:3] += std * noise.standard_normal(3)
                    executed = np.clip(executed, low, high)
                observation, _, terminated, truncated, info = env.step(executed)
                done = terminated or truncated
            if info.get("success", False):
                extra: dict[str, Any] = {SEED_COLUMN: seed}
                if config.disturb_fraction > 0:
                    extra[DISTURBED_COLUMN] = bool(env.unwrapped.disturbed)
                writer.save_episode(prompt, extra=extra)
                saved += 1
                progress.update(1)
            else:
                writer.clear_episode()
                failed += 1
            progress.set_postfix(failed=failed, seed=seed)
            seed += 1
        progress.close()
    attempts = saved + failed
    return CollectReport(
        saved=saved,
        failed=failed,
        total_episodes=writer.num_episodes,
        seconds_per_episode=(time.perf_counter() - started) / attempts if attempts else 0.0,
        next_seed=seed,
    )


def disk_full_message(out: Path, error: OSError) -> str:
    """The one line a full disk ends `tacvla collect` with; it reads the dataset back, so
    the episode count is what a rerun will find."""
    mount = out.resolve()
    while not mount.is_mount():
        mount = mount.parent
    try:
        saved = LeRobotV3Dataset(out).num_episodes
        state = f"{saved} episodes are saved and the dataset is readable"
    except (OSError, ValueError, KeyError) as exc:  # not expected: every write is atomic
        state = f"the dataset cannot be read back ({exc})"
    return (
        f"no space left on the device mounted at {mount} while writing {error.filename}; "
        f"{state}. Free space and rerun the same command to continue."
    )


def main(argv: list[str]) -> None:
    config = tyro.cli(CollectConfig, args=argv)
    try:
        report = collect(config)
    except OSError as exc:
        if exc.errno != errno.ENOSPC:
            raise
        raise SystemExit(f"tacvla collect: {disk_full_message(config.out, exc)}") from None
    print(
        f"{config.task}: saved {report.saved} episodes, dropped {report.failed} failed attempts, "
        f"{report.total_episodes} in {config.out}; {report.seconds_per_episode:.2f} s per "
        f"attempt; next seed {report.next_seed}"
    )
