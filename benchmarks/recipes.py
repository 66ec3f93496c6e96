"""Training recipes compared on validation rollouts: the diagnosis ladder and learning curves.

    python benchmarks/recipes.py train privileged_mlp pixels_state_token --tasks tight_shaft
    python benchmarks/recipes.py eval privileged_mlp pixels_state_token --follow
    python benchmarks/recipes.py fit dp_effnet --tasks in_box
    python benchmarks/recipes.py report --out results/diagnosis privileged_mlp ...

A recipe is a method, model overrides and a training budget, trained per task on the
benchmark's demonstrations (`cache/benchmark/full_flow/data/<task>`, demo seeds from 0), with a
policy snapshot every `--export-every` steps. Every snapshot is rolled out on `--episodes`
validation seeds from `seeds.SELECTION_SEED_START` (2,000,000): disjoint from the
demonstrations, the held-out demonstrations and the evaluation seeds, so choosing a recipe
here never looks at the benchmark's evaluation. Both stages resume (training from its
checkpoint, rollouts per episode); `eval --follow` waits for snapshots as training writes
them, so the two stages can run side by side on the two cores.

`fit` scores every snapshot's open-loop fit as the benchmark does (`tacvla.evaluate.open_loop`,
64 frames): on the training demonstrations and on the held-out ones the benchmark's fit
stage uses (`--held-out-dir`, seeds from 500,000). `report` writes `results.md` (success per
snapshot and task, k/N with 95% Wilson intervals, and the fit where scored),
`learning_curves.png` and `summary.json` (commit and command) to `--out`.
"""

from __future__ import annotations

import itertools
import json
import re
import shlex
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import tyro

from tacvla.benchmark.profiles import PROFILES, TACVLA_FAMILY
from tacvla.data.seeds import SELECTION_SEED_START
from tacvla.evaluate import EvalPlan, PolicySource, eval_seeds, evaluate
from tacvla.evaluate.report import read_records
from tacvla.evaluate.runner import EPISODES_FILE
from tacvla.evaluate.wilson import wilson_interval
from tacvla.methods import get_method
from tacvla.provenance import git_commit
from tacvla.serve.broker import ChunkExecution
from tacvla.train.loop import CHECKPOINT_DIR, POLICY_DIR, RAW_POLICY_DIR, export_raw_weights

# The simulated pad's calibrated contact rule (tacvla.sim.tactile_pad), which the scripted
# experts decide contact with; the model's defaults (20 / 3) are for real pads.
SIM_CONTACT = ("tactile.contact_threshold=5.0", "tactile.contact_min_count=2")
TINY = ("max_state_dim=32", *SIM_CONTACT)
# A wider path from the prefix to the actions: 4 KV heads instead of 1 (tiny's 32-wide value
# channel per layer), and the action expert as wide as the backbone (128, not 64).
WIDE = ("language.num_kv_heads=4", "expert.num_kv_heads=4", "expert.width=128",
        "expert.mlp_dim=384")  # fmt: skip


@dataclass(frozen=True)
class Recipe:
    method: str
    overrides: tuple[str, ...] = ()
    note: str = ""
    steps: int = 3000
    batch_size: int = 32
    lr: float | None = None  # None: the method's own
    ema_decay: float | None = None  # None: the method's own (none for the TacVLA family)
    model_config: str | None = None  # None: the method's default
    # Rolled out also from these flow noise scales (`PolicySource.sampling_noise_scale`),
    # beside the trained one: the same snapshots, another sampler.
    eval_noise_scales: tuple[float, ...] = ()
    # The object pose a `tacvla_privileged` recipe reads is the frozen tower's linear
    # estimate (`tacvla.pose_readout`): `--data-dir` is then a folder the `estimate_pose`
    # stage wrote, whose readout also estimates the pose in evaluation.
    estimated_pose: bool = False


RECIPES: dict[str, Recipe] = {
    "privileged_mlp": Recipe(
        "privileged_mlp", note="object pose + state + tactile, MLP: the data's upper bound"
    ),
    # T3's rung 1 (privileged_mlp: 0, 6, 0 of 20 at 1,000-3,000 steps) on four times the
    # steps: is its ceiling the training or the data and the action interface?
    "privileged_mlp_12k": Recipe(
        "privileged_mlp", note="privileged_mlp trained 12,000 steps instead of 3,000", steps=12000
    ),
    # T3's rung 1 pulls with the object short of the unlock angle once the hand has turned
    # past the expert's (results/diagnosis/privileged_t3_plain/): does it time the pull on
    # its hand's yaw, which follows the object's twist in every demonstration, rather than
    # on the twist itself? The same MLP without the hand's orientation or the arm's joints.
    "privileged_mlp_hand_position": Recipe(
        "privileged_mlp",
        ('state_names=["ee_x","ee_y","ee_z","gripper_width"]',),
        "privileged_mlp reading the hand's position and opening, not its orientation or joints",
    ),
    # Or is one frame too little to time the pull? The expert waits on the twist while the
    # object creeps under a hand already at its turn; DP3, which sees two frames, solves T3.
    "privileged_mlp_history": Recipe(
        "privileged_mlp",
        ("n_obs_steps=2",),
        "privileged_mlp reading the last two frames (velocities), as the baselines read them",
    ),
    # Or is it the regression? DP3 solves T3 from its cloud (14 of 20 in `full`), where the
    # MLP, given the true pose, reaches 26 of 60: the same diffusion head on the pose.
    "privileged_dp3": Recipe(
        "dp3_privileged",
        note="DP3 (dp3_small, its recipe) with the object pose in place of the point cloud",
        steps=6000,
    ),
    # The head solves T3 from the pose (47 of 60) where the MLP regressor does not (26 of 60
    # at 3,000 steps): split its objective from its network. The same U-Net and recipe
    # trained as a regressor, and by TacVLA's flow matching (sampled from N(0, I)).
    "privileged_dp3_regression": Recipe(
        "dp3_privileged",
        ("noise.objective=regression",),
        "privileged_dp3 with its U-Net regressing the chunk by MSE (no noise, no steps)",
        steps=6000,
    ),
    "privileged_dp3_flow": Recipe(
        "dp3_privileged",
        ("noise.objective=flow",),
        "privileged_dp3 with its U-Net trained by TacVLA's flow matching, 10 Euler steps",
        steps=6000,
        eval_noise_scales=(0.0,),
    ),
    # DP3's chunks (16 actions, 8 run) on the regressor: are they what the head gains by?
    "privileged_mlp_h16": Recipe(
        "privileged_mlp",
        ("action_horizon=16",),
        "privileged_mlp predicting 16 actions and running 8, DP3's chunking",
    ),
    "privileged_flow_mlp": Recipe(
        "privileged_mlp",
        ("objective=flow",),
        "privileged_mlp trained by TacVLA's flow matching and sampled as TacVLA samples",
        eval_noise_scales=(0.0,),
    ),
    "privileged_tacvla": Recipe(
        "tacvla_privileged",
        (*TINY, "state_input=token"),
        "TacVLA tiny from pixels, plus the object pose in its state token",
        lr=3e-4,
    ),
    "privileged_wide_ema": Recipe(
        "tacvla_privileged",
        (*TINY, "state_input=token", *WIDE),
        "privileged_tacvla with 4 KV heads (not 1) and the action expert as wide as the "
        "backbone, and openpi's EMA of the weights (0.99)",
        lr=3e-4,
        ema_decay=0.99,
    ),
    "privileged_expert_state": Recipe(
        "tacvla_privileged",
        (*TINY, "state_input=expert"),
        "privileged_tacvla with the state (and pose) added to every action token's input",
        lr=3e-4,
    ),
    "pixels_expert_state": Recipe(
        "tacvla",
        (*TINY, "state_input=expert"),
        "TacVLA tiny from pixels, the state added to every action token's input",
        lr=3e-4,
    ),
    "privileged_long": Recipe(
        "tacvla_privileged",
        (*TINY, "state_input=token"),
        "privileged_tacvla trained 3x longer (9,000 steps, about 105 epochs of one task)",
        steps=9000,
        lr=3e-4,
        eval_noise_scales=(0.0,),
    ),
    "pixels_state_prompt": Recipe(
        "tacvla",
        TINY,
        "TacVLA tiny from pixels, state as digits in the prompt (pi0.5's input)",
        lr=3e-4,
    ),
    "pixels_state_token": Recipe(
        "tacvla",
        (*TINY, "state_input=token"),
        "TacVLA tiny from pixels, state as one projected token",
        lr=3e-4,
    ),
    "effnet_state_token": Recipe(
        "tacvla",
        (*TINY, "state_input=token"),
        "TacVLA tiny, frozen ImageNet EfficientNet-Lite0 tower (cached), state token",
        model_config="tiny-effnet",
        lr=3e-4,
    ),
    "effnet_long": Recipe(
        "tacvla",
        (*TINY, "state_input=token"),
        "effnet_state_token trained 3x longer (9,000 steps), as privileged_long",
        model_config="tiny-effnet",
        steps=9000,
        lr=3e-4,
        eval_noise_scales=(0.0,),
    ),
    "effnet_pose_aux": Recipe(
        "tacvla",
        (*TINY, "state_input=token", "pose_auxiliary_weight=1.0"),
        "effnet_long plus the training-only auxiliary loss that regresses the object pose "
        "from the state token (the pose is never an input)",
        model_config="tiny-effnet",
        steps=9000,
        lr=3e-4,
        eval_noise_scales=(0.0,),
    ),
    "effnet_pose_values": Recipe(
        "tacvla",
        (*TINY, "state_input=token", "pose_auxiliary_weight=1.0", "pose_auxiliary_source=values"),
        "effnet_pose_aux with the pose regressed from the state token's last-layer attention "
        "values (what the action expert reads), not its output (which it never reads)",
        model_config="tiny-effnet",
        steps=6000,
        lr=3e-4,
        eval_noise_scales=(0.0,),
    ),
    "pixels_pose_aux": Recipe(
        "tacvla",
        (*TINY, "state_input=token", "pose_auxiliary_weight=1.0"),
        "TacVLA tiny (SigLIP tower from scratch) with the auxiliary pose loss, 9,000 steps",
        steps=9000,
        lr=3e-4,
        eval_noise_scales=(0.0,),
    ),
    "effnet_wide_ema": Recipe(
        "tacvla",
        (*TINY, "state_input=token", "expert.width=128", "expert.mlp_dim=384"),
        "effnet_state_token with the action expert as wide as the backbone and openpi's "
        "EMA of the weights (0.99)",
        model_config="tiny-effnet",
        lr=3e-4,
        ema_decay=0.99,
    ),
}


def _full_profile_recipes() -> dict[str, Recipe]:
    # The `full_flow` benchmark's TacVLA-family runs (the profile called `full` until stop
    # 41) under their method names, so that `eval tacvla no_tactile --cache-dir
    # cache/benchmark/full_flow/train` draws the validation learning curves of the very
    # models it reports (from their exported snapshots); `train` with these names trains
    # the same recipe here.
    full = PROFILES["full_flow"]
    return {
        m: Recipe(
            m,
            full.model_overrides[m],
            f"the full_flow benchmark profile's {m}",
            steps=full.train_steps,
            batch_size=full.batch_size,
            lr=full.learning_rates.get(m),
            model_config=full.model_configs.get(m),
        )
        for m in (*TACVLA_FAMILY, "diffusion_policy")
    }


RECIPES |= _full_profile_recipes()
# Diffusion Policy on a pretrained encoder (the alternative to its from-scratch
# ResNets): the full_flow profile's budget, sampled with DDIM 10 as the profile's Diffusion Policy
# was when this ran (`results/learning/dp_effnet/`); the profile has since moved to DDPM 10.
RECIPES["dp_effnet"] = Recipe(
    "diffusion_policy",
    ("noise.scheduler=ddim", "noise.inference_steps=10"),
    "Diffusion Policy on the frozen ImageNet EfficientNet-Lite0's cached cells, DDIM 10",
    steps=RECIPES["diffusion_policy"].steps,
    model_config="dp_effnet",
)


def _full_tacvla_with(override: str, note: str) -> Recipe:
    """The full_flow profile's TacVLA recipe with one model override more."""
    full = RECIPES["tacvla"]
    return replace(full, overrides=(*full.overrides, override), note=note)


# Against the proprioceptive shortcut the pose probes measured (results/diagnosis/): the
# full_flow profile's TacVLA recipe with training-only noise on the normalized state.
RECIPES |= {
    f"state_noise_{std:g}": _full_tacvla_with(
        f"state_noise_std={std}",
        f"the full_flow profile's tacvla with training-only N(0, {std:g}^2) noise on the "
        "normalized state",
    )
    for std in (0.2, 1.0)
}
# The baselines' chunking (predict 16 actions, run 8 before re-planning) for the full
# profile's TacVLA: the press-clip trace (results/diagnosis/trace_press_clip.md) finds the
# squeeze at the 7th action of every re-planned 10-action chunk, of which 5 run.
RECIPES["tacvla_h16"] = _full_tacvla_with(
    "action_horizon=16",
    "the full_flow profile's tacvla predicting 16 actions and running 8 (the baselines' chunking)",
)
# Against the blocked-camera collapse `full_lossless` measured on T4 (every TacVLA variant
# from 15 or fewer to 2 of 20 with the front camera black; no demonstration shows one):
# training-only camera dropout, each camera's frame black in a quarter of the samples.
RECIPES["camera_blank"] = _full_tacvla_with(
    "camera_blank_prob=0.25",
    "the full_flow profile's tacvla with each training sample's frame of each camera replaced "
    "by a black one with probability 0.25",
)
# Against the approach the dropout broke at one of three training seeds on T4 (seed 1: 3 of 20
# blocked, 2 nominal; without dropout 15 nominal; results/diagnosis/trace_camera_blank_seeds_t4.md):
# the same dropout at 0.1, both cameras black together in 1% of samples instead of 6%.
RECIPES["camera_blank_0.1"] = _full_tacvla_with(
    "camera_blank_prob=0.1",
    "camera_blank at probability 0.1 per camera instead of 0.25",
)
RECIPES["camera_blank_no_tactile"] = replace(
    RECIPES["camera_blank"],
    method="no_tactile",
    overrides=(*RECIPES["no_tactile"].overrides, "camera_blank_prob=0.25"),
    note="camera_blank without tactile tokens (the full_flow profile's no_tactile, camera dropout)",
)
RECIPES["camera_blank_no_gating"] = replace(
    RECIPES["camera_blank"],
    method="no_gating",
    overrides=(*RECIPES["no_gating"].overrides, "camera_blank_prob=0.25"),
    note="camera_blank without the contact gate (the full_flow profile's no_gating, camera "
    "dropout)",
)
# Against the shortcut the localization probes measured: the object's position read off the
# cells alone (`tacvla.pose_readout`), handed to the policy in its state token.
RECIPES["estimated_pose"] = replace(
    RECIPES["tacvla"],
    method="tacvla_privileged",
    estimated_pose=True,
    note="the full_flow profile's tacvla reading, in its state token, the object pose a ridge "
    "readout of the frozen tower's cells estimates (out of fold in training)",
)
# What touch adds once the pose is read: the same recipe without tactile tokens.
RECIPES["estimated_pose_no_tactile"] = replace(
    RECIPES["estimated_pose"],
    method="no_tactile_privileged",
    note="estimated_pose without tactile tokens (pi0.5 no tactile reading the estimated pose)",
)
# Against the contact-place cue the press-clip trace measured: a 5 mm lower grasp moves the
# contact 2 pad rows, and the model then never carries the freed clip to the bowl.
RECIPES["tactile_shift"] = _full_tacvla_with(
    "tactile_shift_rows=3",
    "the full_flow profile's tacvla with each training sample's pad image moved a random 0-3 "
    "rows up or down",
)
# The third variant of the family: the `full_dart_lossless` profile's no_gating (pad shifts,
# no contact gate).
RECIPES["no_gating_shift"] = replace(
    RECIPES["no_gating"],
    overrides=(*RECIPES["no_gating"].overrides, "tactile_shift_rows=3"),
    note="the full_flow profile's no_gating with tactile_shift's pad shifts",
)


def _with_ema(name: str) -> Recipe:
    """Recipe `name` exporting openpi's EMA of the weights (its TrainConfig default, decay
    0.99) in place of the raw weights. The EMA leaves the optimization untouched, so each
    snapshot is `name`'s training run of that seed, averaged."""
    note = f"{name} exporting openpi's EMA of the weights (decay 0.99)"
    return replace(RECIPES[name], ema_decay=0.99, note=note)


# Against the seed-to-seed spread of the pad-shift recipe (T2, 6,000 steps: 4, 1, 1 of 20
# over three training seeds), then for each variant of the family and the camera dropout.
RECIPES |= {
    f"{name}_ema": _with_ema(name)
    for name in (
        "tactile_shift",
        "no_gating_shift",
        "no_tactile",
        "camera_blank",
        "camera_blank_no_tactile",
    )
}


# Against T3's curves still rising at the end of the 6,000-step schedule (`tactile_shift_ema` on
# DART lossless shaft rotation, three training seeds: 0, 0, 1 and 0, 0, 2 of 20 at 3,000-4,500
# steps, 4, 0, 4 at 6,000; results/learning/dart_lossless_t3_ema*/): the same run on twice
# the schedule, the cosine decaying over 12,000 steps.
RECIPES["tactile_shift_ema_12k"] = replace(
    RECIPES["tactile_shift_ema"],
    steps=2 * RECIPES["tactile_shift_ema"].steps,
    note="tactile_shift_ema trained 12,000 steps (about 128 epochs) instead of 6,000",
)


# Against T3's slow curves (`tactile_shift_ema` on the plain lossless data: 0, 0, 2, 5 of 20
# at 1,500-6,000 steps): given the pose, DP3's U-Net learned T3 by MSE regression at once
# (15 of 20 at 1,500 steps) and by flow matching late (0, 4, 13, 15 from zero noise;
# results/diagnosis/privileged_t3_plain/). The same TacVLA run with its expert regressing.
RECIPES["tactile_shift_ema_regression"] = replace(
    RECIPES["tactile_shift_ema"],
    overrides=(*RECIPES["tactile_shift_ema"].overrides, "objective=regression"),
    note="tactile_shift_ema with the action expert regressing the chunk (one point of the flow)",
)
# Against the cost of the 6,000-step schedule, where the regression's best snapshot was its
# 3,000-step one on the plain lossless data (T1 15 of 20 against 12 at 6,000, T2 11 against 7,
# T4 18 and 18; results/learning/regression_t*_plain/, regression_t4/): the same run with its
# cosine decaying over 3,000 steps, half the training.
RECIPES["tactile_shift_ema_regression_3k"] = replace(
    RECIPES["tactile_shift_ema_regression"],
    steps=3000,
    note="tactile_shift_ema_regression on a 3,000-step schedule instead of 6,000",
)


@dataclass(frozen=True)
class Args:
    stage: tyro.conf.Positional[str]
    """train, eval, fit, report, or estimate_pose (for the `estimated_pose` recipes)."""
    recipes: tyro.conf.Positional[tuple[str, ...]]
    tasks: tuple[str, ...] = ("tight_shaft", "in_box")
    episodes: int = 10
    export_every: int = 1000
    data_dir: str = "cache/benchmark/full_flow/data"
    held_out_dir: str = "cache/benchmark/full_flow/validation"
    """fit: the held-out demonstrations (the benchmark's fit stage's)."""
    fit_frames: int = 64
    cache_dir: str = "cache/recipes"
    out: str = "results/learning"
    execute_steps: tuple[int, ...] = ()
    """eval / report: also roll every snapshot out executing each of these many actions per
    chunk before re-planning (beside its config's own)."""
    commit_steps: tuple[int, ...] = ()
    """eval / report: also roll every snapshot out starting each re-planned chunk with this
    many actions the last one planned and did not run (TacVLA; `EvalPlan.commit_steps`)."""
    follow: bool = False
    """eval: keep waiting for snapshots until every recipe's training has finished."""
    threads: int = 1
    train_seed: int = 0
    """train: the run's seed (initialization, data order, flow noise); the benchmark's is 0.
    Another seed, in another `--cache-dir`, repeats a recipe to measure its spread."""
    true_pose: bool = False
    """eval / report: also roll `estimated_pose` recipes out given the simulator's true pose
    instead of the readout's estimate (a counter-experiment: is the estimate what fails?)."""
    conditions: tuple[str, ...] = ()
    """eval / report: also roll every snapshot out under each of these episode conditions
    (`tacvla.sim.perturbations.CONDITIONS`, e.g. `block_camera`), on the same seeds."""
    raw_weights: bool = False
    """eval / report: for recipes that export an EMA, also roll out the run's raw final
    weights (`policy_raw/`; exported from its last checkpoint for a run that predates it),
    nominal and under each condition: the EMA's counterpart in the same training run."""
    pose_dir: str = "cache/estimated_pose"
    """estimate_pose: where the datasets with the estimated pose go (`--data-dir` is read)."""


def run_dir(args: Args, recipe: str, task: str) -> Path:
    return Path(args.cache_dir) / recipe / task


def train(args: Args) -> None:
    from tacvla.train import TrainConfig, train_on_datasets

    for name in args.recipes:
        recipe = RECIPES[name]
        for task in args.tasks:
            out = run_dir(args, name, task)
            if (out / POLICY_DIR).is_dir():
                continue
            print(f"== train {name} on {task}", flush=True)
            config = TrainConfig(
                method=recipe.method,
                model_config=recipe.model_config,
                model_override=recipe.overrides,
                datasets=(str(Path(args.data_dir) / task),),
                output_dir=str(out),
                steps=recipe.steps,
                batch_size=recipe.batch_size,
                lr=recipe.lr,
                ema_decay=recipe.ema_decay,
                save_every=500,
                export_every=args.export_every,
                resume=True,
                seed=args.train_seed,
            )
            # The commit of the code this run loads, read before it starts: editing the tree
            # while it trains must not change what its record says it ran.
            started, commit = time.perf_counter(), git_commit()
            train_on_datasets(config)
            record = {"seconds": time.perf_counter() - started, "commit": commit}
            record["data"] = dataset_record(Path(args.data_dir) / task)
            (out / "train_seconds.json").write_text(json.dumps(record))


def dataset_record(root: Path) -> dict[str, Any]:
    """What a run trained on, for its report: the dataset, its episodes and their seeds."""
    from tacvla.data.collect import SEED_COLUMN
    from tacvla.data.lerobot_v3 import LeRobotV3Dataset

    seeds = [e.get(SEED_COLUMN) for e in LeRobotV3Dataset(root).episodes]
    span = None if None in seeds else [int(min(seeds)), int(max(seeds))]  # None: not recorded
    return {"path": str(root), "episodes": len(seeds), "seeds": span}


def data_cell(train_record: dict[str, Any] | None) -> str:
    """A run's demonstrations as the report's Data table gives them."""
    data = (train_record or {}).get("data")
    if data is None:
        return "not recorded (trained before runs recorded their data)"
    seeds = "seeds not recorded" if data["seeds"] is None else "seeds {}-{}".format(*data["seeds"])
    return f"`{data['path']}`, {data['episodes']} episodes, {seeds}"


def train_seed_cell(run: Path) -> str:
    """A run's training seed as its last checkpoint's config records it ("-": no checkpoint)."""
    config = run / CHECKPOINT_DIR / "config.json"
    if not config.is_file():
        return "-"
    return str(json.loads(config.read_text())["train"]["seed"])


@dataclass(frozen=True)
class Variant:
    """How a snapshot is rolled out: the trained sampler and chunking (all defaults), another
    flow noise scale (`PolicySource.sampling_noise_scale`), another number of executed
    actions per chunk (`ChunkExecution.execute_steps`), chunks started from committed actions
    (`EvalPlan.commit_steps`), for an `estimated_pose` recipe the simulator's true pose in
    place of the estimate it trained on, or another episode condition (`block_camera`). The
    same weights either way, except `raw_weights`: for a recipe that exports an EMA, the same
    run's raw final weights (under the trained sampler, in each condition)."""

    noise_scale: float | None = None
    execute_steps: int | None = None
    commit_steps: int = 0
    true_pose: bool = False
    condition: str = "nominal"
    raw_weights: bool = False

    def suffix(self) -> str:
        noise = "" if self.noise_scale is None else f"_noise{self.noise_scale:g}"
        execute = "" if self.execute_steps is None else f"_exec{self.execute_steps}"
        commit = f"_commit{self.commit_steps}" if self.commit_steps else ""
        condition = "" if self.condition == "nominal" else f"_{self.condition}"
        raw = "_raw" if self.raw_weights else ""
        return noise + execute + commit + ("_truepose" if self.true_pose else "") + raw + condition

    def label(self, recipe: str) -> str:
        if self.raw_weights:
            recipe = f"{recipe} (raw weights)"
        if self.condition != "nominal":
            return f"{recipe} ({self.condition.replace('_', ' ')})"
        if self.true_pose:
            return f"{recipe} (true pose)"
        if self.noise_scale is not None:
            return f"{recipe} (noise x{self.noise_scale:g})"
        if self.execute_steps is not None:
            return f"{recipe} (k = {self.execute_steps})"
        if self.commit_steps:
            return f"{recipe} (commit {self.commit_steps})"
        return recipe


def eval_dir(out: Path, step: int, variant: Variant) -> Path:
    """Where the rollouts of the snapshot at `step` under `variant` go."""
    return out / f"eval_step{step:06d}{variant.suffix()}"


def _variants(args: Args, recipe: str) -> list[Variant]:
    return [
        Variant(),
        *(Variant(noise_scale=s) for s in RECIPES[recipe].eval_noise_scales),
        *(Variant(execute_steps=k) for k in args.execute_steps),
        *(Variant(commit_steps=k) for k in args.commit_steps),
        *([Variant(true_pose=True)] if args.true_pose and RECIPES[recipe].estimated_pose else []),
        *(Variant(condition=c) for c in args.conditions),
        *(
            Variant(raw_weights=True, condition=c)
            for c in ("nominal", *args.conditions)
            if args.raw_weights and RECIPES[recipe].ema_decay
        ),
    ]


def _snapshots(out: Path) -> list[tuple[int, Path]]:
    """(step, policy folder) of every exported snapshot, the final policy included."""
    found = []
    for path in out.glob("policy*"):
        match = re.fullmatch(r"policy_step(\d+)", path.name)
        if match and (path / "method.json").is_file():
            found.append((int(match.group(1)), path))
    final = out / POLICY_DIR
    if (final / "method.json").is_file():
        steps = json.loads((out / "checkpoints/last/trainer.json").read_text())["step"]
        found.append((int(steps), final))
    return sorted(found)


def evaluate_snapshots(args: Args) -> None:
    import torch

    torch.set_num_threads(args.threads)
    seeds = eval_seeds(args.episodes, SELECTION_SEED_START)
    runs = [run_dir(args, name, task) for name in args.recipes for task in args.tasks]
    while True:
        # Read before the pass: a training that finishes during it gets one more pass, for
        # the final policy it exported meanwhile.
        training = [out for out in runs if not (out / POLICY_DIR).is_dir()]
        for name in args.recipes:
            for task in args.tasks:
                out = run_dir(args, name, task)
                for (step, policy), variant in itertools.product(
                    _snapshots(out), _variants(args, name)
                ):
                    if variant.raw_weights:  # the final step's raw weights alone
                        if policy.name != POLICY_DIR:
                            continue
                        policy = _raw_policy(out)
                    target = eval_dir(out, step, variant)
                    if len(read_records(target / EPISODES_FILE)) >= len(seeds):
                        continue
                    label = variant.label(name)
                    print(f"== eval {label} on {task} at step {step}", flush=True)
                    plan = EvalPlan(
                        cells=((task, variant.condition),),
                        seeds=seeds,
                        execution=ChunkExecution(execute_steps=variant.execute_steps),
                        commit_steps=variant.commit_steps,
                        method_label=label,
                        env_factory=_env_factory(args, RECIPES[name], variant),
                    )
                    source = PolicySource(
                        checkpoint=str(policy), sampling_noise_scale=variant.noise_scale
                    )
                    evaluate(source, plan, target)
        if not (args.follow and training):
            return
        time.sleep(30)


def _raw_policy(out: Path) -> Path:
    raw = out / RAW_POLICY_DIR
    return raw if (raw / "method.json").is_file() else export_raw_weights(out)


def _frame_encoder(recipe: Recipe) -> Any:
    from tacvla.model.build import frame_encoder
    from tacvla.model.configs import get_config

    return frame_encoder(get_config(recipe.model_config or "tiny").vision)


def _env_factory(args: Args, recipe: Recipe, variant: Variant) -> Any:
    from tacvla.evaluate.runner import sim_env
    from tacvla.pose_readout import estimated_pose_envs

    if not recipe.estimated_pose or variant.true_pose:
        return sim_env
    return estimated_pose_envs(Path(args.data_dir), _frame_encoder(recipe))


def estimate_pose(args: Args) -> None:
    """Write `--pose-dir`/<task>: `--data-dir`/<task> with the object pose replaced by the
    estimate of a ridge readout of the frozen tower's cells (`tacvla.pose_readout`), for
    the `estimated_pose` recipes."""
    from tacvla.pose_readout import write_estimated_pose_dataset

    for name in args.recipes:
        encoder = _frame_encoder(RECIPES[name])
        for task in args.tasks:
            out = Path(args.pose_dir) / task
            print(f"== estimate the pose of {task} into {out}", flush=True)
            summary = write_estimated_pose_dataset(Path(args.data_dir) / task, out, encoder)
            print(json.dumps(summary), flush=True)


def fit_path(out: Path, step: int) -> Path:
    return out / f"fit_step{step:06d}.json"


def fit_snapshots(args: Args) -> None:
    import torch

    from tacvla.evaluate.open_loop import method_open_loop_fit
    from tacvla.methods import load_exported

    torch.set_num_threads(args.threads)
    for name, task in itertools.product(args.recipes, args.tasks):
        out = run_dir(args, name, task)
        for step, policy in _snapshots(out):
            target = fit_path(out, step)
            if target.is_file():
                continue
            print(f"== fit {name} on {task} at step {step}", flush=True)
            method, model = load_exported(policy)
            record: dict[str, object] = {"frames": args.fit_frames, "commit": git_commit()}
            for split, root in (("train", args.data_dir), ("held_out", args.held_out_dir)):
                scored = method_open_loop_fit(
                    method, model, Path(root) / task, frames=args.fit_frames
                )
                record[split] = scored.mean
            target.write_text(json.dumps(record) + "\n")


def _fit_cell(run: Path, step: int) -> str:
    path = fit_path(run, step)
    if not path.is_file():
        return "-"
    scored = json.loads(path.read_text())
    return f"{scored['train']:.2f} / {scored['held_out']:.2f}"


def report(args: Args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, curves, fits = [], {}, {}
    runs = [(n, variant) for n in args.recipes for variant in _variants(args, n)]
    labels = [variant.label(n) for n, variant in runs]
    for (name, variant), task in itertools.product(runs, args.tasks):
        label = variant.label(name)
        run = run_dir(args, name, task)
        points = []
        for step, _ in _snapshots(run):
            records = read_records(eval_dir(run, step, variant) / EPISODES_FILE)
            # The fit is the snapshot's: it gets a row under the trained sampler, and another
            # variant only where that variant was rolled out. The raw weights have none.
            fit = fit_path(run, step)
            scored = fit.is_file() and not variant.raw_weights
            if not records and (variant != Variant() or not scored):
                continue
            k, n = sum(r.success for r in records), len(records)
            success = "-"
            if records:
                low, high = wilson_interval(k, n)
                success = f"{k}/{n} {100 * k / n:.0f}% [{100 * low:.0f}, {100 * high:.0f}]"
                points.append({"step": step, "successes": k, "episodes": n})
            if scored:
                fits.setdefault((label, task), []).append(
                    {"step": step, **json.loads(fit.read_text())}
                )
            fit_cell = _fit_cell(run, step) if scored else "-"
            rows.append(f"| {label} | {task} | {step} | {success} | {fit_cell} |")
        seconds = run / "train_seconds.json"
        curves[(label, task)] = {
            "points": points,
            "fit": fits.get((label, task), []),
            "train_seconds": json.loads(seconds.read_text()) if seconds.is_file() else None,
        }
    command = "python benchmarks/recipes.py " + shlex.join(sys.argv[1:])
    commit = git_commit()
    lines = [
        f"# Recipes on validation rollouts (`{out.name}`)",
        "",
        f"Command: `{command}`. Commit `{commit}`. Each run trained on the demonstrations "
        "the Data table names; rollouts on the first N validation seeds from "
        f"{SELECTION_SEED_START:,} (never the evaluation seeds; N per cell). Cells: k/N, "
        "rate, [95% Wilson interval].",
        "",
        "| recipe | what it is | method | model config | overrides | steps | batch | EMA |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in args.recipes:
        r = RECIPES[name]
        lines.append(
            f"| {name} | {r.note} | {r.method} "
            f"| {r.model_config or get_method(r.method).default_config} "
            f"| {' '.join(r.overrides) or '-'} | {r.steps} "
            f"| {r.batch_size} | {r.ema_decay or '-'} |"
        )
    lines += [
        "",
        "Fit: open-loop relative MSE on the training / held-out demonstrations (0 reproduces "
        "them, 1 is the mean action), where `fit` scored it.",
        "",
        "| recipe | task | step | success | fit |",
        "|---|---|---|---|---|",
        *rows,
        "",
        "Data: the demonstrations each run trained on, and its training seed.",
        "",
        "| recipe | task | demonstrations | training seed |",
        "|---|---|---|---|",
        *[
            f"| {name} | {task} | {data_cell(curves[(name, task)]['train_seconds'])} "
            f"| {train_seed_cell(run_dir(args, name, task))} |"
            for name, task in itertools.product(args.recipes, args.tasks)
        ],
        "",
    ]
    (out / "results.md").write_text("\n".join(lines) + "\n")
    summary = {
        "command": command,
        "commit": commit,
        "recipes": {n: RECIPES[n].__dict__ for n in args.recipes},
        "curves": {f"{n}/{t}": v for (n, t), v in curves.items()},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=list) + "\n")
    figure, axes = plt.subplots(1, len(args.tasks), figsize=(5 * len(args.tasks) + 2.5, 3.8))
    axes = [axes] if len(args.tasks) == 1 else list(axes)
    for axis, task in zip(axes, args.tasks, strict=True):
        for index, label in enumerate(labels):
            points = curves[(label, task)]["points"]
            if points:  # one colour per recipe in every panel
                axis.plot(
                    [p["step"] for p in points],
                    [100 * p["successes"] / p["episodes"] for p in points],
                    marker="o",
                    label=label,
                    color=plt.cm.tab20(index % 20),
                )
        axis.set(title=task, xlabel="training steps", ylabel="validation success (%)")
        axis.set_ylim(-5, 105)
        axis.grid(alpha=0.3)
    legend = {}  # every curve of every panel, once
    for axis in axes:
        for handle, label in zip(*axis.get_legend_handles_labels(), strict=True):
            legend.setdefault(label, handle)
    axes[-1].legend(
        legend.values(), legend.keys(), fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1)
    )
    figure.tight_layout()
    figure.savefig(out / "learning_curves.png", dpi=120)
    print((out / "results.md").read_text())


def main() -> None:
    args = tyro.cli(Args)
    unknown = sorted(set(args.recipes) - set(RECIPES))
    if unknown:
        raise SystemExit(f"unknown recipes {unknown}; known: {sorted(RECIPES)}")
    stages = {
        "train": train,
        "eval": evaluate_snapshots,
        "fit": fit_snapshots,
        "report": report,
        "estimate_pose": estimate_pose,
    }
    if args.stage not in stages:
        raise SystemExit(f"unknown stage {args.stage!r}; expected one of {sorted(stages)}")
    stages[args.stage](args)


if __name__ == "__main__":
    main()
