"""The benchmark's sizes (`PROFILES`: micro, quick, full), the methods it compares, the
model overrides every run applies and the ways evaluation runs a policy's chunks."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

from tacvla.serve.broker import PAPER_EXECUTION, ChunkExecution
from tacvla.task_facts import DISASSEMBLY_TASKS, TASK_IDS

ALL_METHODS = ("tacvla", "no_gating", "no_tactile", "diffusion_policy", "dp3")
ABLATION_METHODS = ("tacvla", "no_gating", "no_tactile")
# The paper's ablations plus the graded gate (beyond the paper): the TacVLA model family.
TACVLA_FAMILY = (*ABLATION_METHODS, "tacvla_graded")
# Diffusion Policy samples with its published DDPM scheduler strided to 10 steps instead of
# 100 (the same trained model): 100 denoising steps cost ~10x more per chunk, which 2 CPU
# cores cannot afford over hundreds of evaluation episodes. DDIM in 10 steps, used before,
# scored the in-box model's open-loop fit 0.78 / 0.66 (training / held-out demonstrations)
# where DDPM in 10 steps scores 0.40 / 0.46 and DDPM 100 0.44 / 0.34 (same weights;
# `benchmarks/diagnosis_probes.py --probes dp_samplers`). DP3 keeps its published DDIM 10.
# The simulator's state is 17-D; TacVLA's padded state width must hold it.
MODEL_OVERRIDES: dict[str, tuple[str, ...]] = {
    "diffusion_policy": ("noise.inference_steps=10",),
    **{m: ("max_state_dim=32",) for m in TACVLA_FAMILY},
}
# The full profile's TacVLA recipe, chosen on validation rollouts (`benchmarks/recipes.py`,
# `results/learning/`: `effnet_long` on in_box, 17/20 from zero noise at step 6,000 of a
# 9,000-step schedule): the frozen ImageNet EfficientNet-Lite0 tower, the state as one
# projected token instead of digits in the prompt, and the flow sampled from zero noise
# instead of N(0, I). With its own 6,000-step schedule the same recipe reached 11/20 on
# those validation seeds (`results/learning/full_in_box/`).
FULL_TACVLA = ("state_input=token", "sampling_noise_scale=0")


def execution_text(execution: ChunkExecution) -> str:
    """A profile's execution in a clause, for the plan and the report."""
    if execution == PAPER_EXECUTION:
        return "each chunk runs its method's execute_steps actions (the paper's broker)"
    parts = [f"execution `{execution.name}`"]
    if execution.execute_steps is not None:
        parts.append(f"each chunk runs {execution.execute_steps} action(s)")
    if execution.free_steps is not None:
        parts.append(
            f"a re-plan after {execution.free_steps} action(s) while the pad feels nothing "
            "and execute_steps in contact"
        )
    if execution.ensemble is not None:
        parts.append(
            f"the temporal ensemble of the one-action chunks (weighted {execution.statistic}, "
            f"decay {execution.ensemble})"
        )
    head, *rest = parts
    return head + (": " + ", ".join(rest) if rest else "")


# Beyond the paper (`results/diagnosis/contact_aware_execution/`): chosen on 50 validation
# seeds per task with the graded-gate models of `full_lossless_regression`, where it solved
# 152 of 250 against the paper's broker's 108 (re-planning alone after 1 or 2 actions: 105,
# 120; ensembled at every step, the pad unread: 144). ACT's published decay, not tuned.
CONTACT_AWARE = ChunkExecution(free_steps=1, ensemble=0.01, name="contact_aware")
# Beyond the paper (`results/diagnosis/contact_aware_execution/`): a re-plan after every
# action, everywhere, each action the weighted median of the chunks' predictions for it
# (ACT's weights) instead of their mean. Chosen on the same 250 validation episodes, where
# it solved 186 against `CONTACT_AWARE`'s 152 (the mean at every step: 144; the median in
# free space only, contact chunks run as planned: 154). It reads no pad.
MEDIAN_ENSEMBLE = ChunkExecution(
    execute_steps=1, ensemble=0.01, statistic="median", name="median_ensemble"
)


@dataclass(frozen=True)
class Profile:
    """One benchmark size. Cells: nominal for every task, block_camera for the disassembly
    tasks (the paper's figure), human_disturbance for in_box, plus `extra_conditions`."""

    name: str
    note: str
    tasks: tuple[str, ...] = TASK_IDS
    methods: tuple[str, ...] = ALL_METHODS
    demos_per_task: int = 50
    # DART-style demonstrations (`tacvla collect --perturb-std`, Laskey et al. 2017): m per
    # step of Gaussian noise on the expert's executed free-space moves, its recorded actions
    # unchanged. 0: the expert's own path. The held-out demonstrations stay unperturbed.
    demo_perturb_std: float = 0.0
    # Cameras stored losslessly (`tacvla collect --lossless-video`) instead of in LeRobot's
    # AV1, in the training and the held-out demonstrations alike: the frames the image
    # methods train on are then the frames evaluation renders.
    lossless_video: bool = False
    # Where each position action starts, in the demonstrations and in evaluation alike
    # (`tacvla.sim.env.POSITION_STEPS`): "target", the controller's target pose, where
    # steps the hand cannot follow add up (`results/diagnosis/windup/`), or "hand", the
    # hand's measured position (beyond the paper).
    position_steps: str = "target"
    train_steps: int = 3000
    batch_size: int = 32
    warmup_steps: int = 100
    # The TacVLA family trains from scratch here (no pi05_base offline), so it needs a higher
    # peak than pi0.5's fine-tuning 2.5e-5; the baselines keep their published 1e-4.
    learning_rates: dict[str, float] = field(
        default_factory=lambda: {m: 3e-4 for m in TACVLA_FAMILY}
    )
    ema_decay: float | None = None  # None: each method's default (EMA for the baselines)
    # method -> the decay of its EMA of the weights, over `ema_decay` for that method.
    ema_decays: dict[str, float] = field(default_factory=dict)
    episodes: int = 20
    max_steps: int | None = None  # None: each task's own time limit
    image_size: int = 96
    protocol: Literal["multi_task", "per_task"] = "multi_task"
    extra_conditions: tuple[str, ...] = ()
    model_configs: dict[str, str] = field(default_factory=dict)  # method -> config name
    model_overrides: dict[str, tuple[str, ...]] = field(
        default_factory=lambda: dict(MODEL_OVERRIDES)
    )  # method -> KEY=VALUE overrides
    # Evaluation processes; None: one per core (`tacvla.evaluate.runner.default_workers`).
    # The pool once stalled here: its workers' numpy BLAS threads spun on each other (see
    # `tacvla.threads`); with one thread per pool per worker it scales with the cores.
    eval_workers: int | None = None
    # Also export the policy every this many training steps (`policy_step<N>/`), so that
    # `benchmarks/recipes.py eval` can draw each model's validation learning curve.
    export_every: int | None = None
    fit_frames: int = 64  # demonstration frames per task for the open-loop fit
    validation_demos: int = 10  # held-out demonstrations per task for the open-loop fit
    execution: ChunkExecution = PAPER_EXECUTION
    # The profile whose cache (demonstrations, trained models, fits) this one evaluates under
    # its own `execution`, every other setting equal to that profile's; None: its own cache.
    models_from: str | None = None
    # The seed every model trains from (weights, batches, augmentation); another seed trains
    # and evaluates in folders of its own (`train_seed<S>/`, ...) beside seed 0's in the same
    # cache, on the same data: the spread between models that only the seed tells apart.
    train_seed: int = 0

    @property
    def cache_name(self) -> str:
        """The folder of this profile's cache under the cache root."""
        return self.models_from or self.name

    @property
    def eval_stage(self) -> str:
        """The cache folder (and ledger stage) of its evaluations: one per execution, so
        that profiles sharing a cache keep their episodes apart."""
        default = self.execution == PAPER_EXECUTION
        return ("eval" if default else f"eval_{self.execution.name}") + self._seed_suffix

    @property
    def train_stage(self) -> str:
        """The cache folder (and ledger stage) of its trained models."""
        return "train" + self._seed_suffix

    @property
    def fit_stage(self) -> str:
        """The cache folder (and ledger stage) of its models' open-loop fits."""
        return "fit" + self._seed_suffix

    @property
    def _seed_suffix(self) -> str:
        return f"_seed{self.train_seed}" if self.train_seed else ""

    def ema_decay_of(self, method: str) -> float | None:
        """The EMA decay `method` trains with (None: the method's default)."""
        return self.ema_decays.get(method, self.ema_decay)

    def cells(self) -> list[tuple[str, str]]:
        """(task, condition) pairs evaluated for every method."""
        cells = [(task, "nominal") for task in self.tasks]
        cells += [(task, "block_camera") for task in self.tasks if task in DISASSEMBLY_TASKS]
        cells += [(task, "human_disturbance") for task in self.tasks if task == "in_box"]
        cells += [(task, cond) for cond in self.extra_conditions for task in self.tasks]
        return cells

    def unit_names(self) -> list[str]:
        """The training units: "all" for one multi-task model, else one per task."""
        return ["all"] if self.protocol == "multi_task" else list(self.tasks)

    def protocol_text(self) -> str:
        """The protocol in a sentence, for the plan and the report."""
        models = (
            "one model per method over all tasks"
            if self.protocol == "multi_task"
            else "one model per method and task (the paper's protocol)"
        )
        demos = f"{self.demos_per_task} demos per task"
        if self.demo_perturb_std > 0:
            demos += f" (DART, free-space moves perturbed by {self.demo_perturb_std} m per step)"
        if self.lossless_video:
            demos += ", cameras stored losslessly"
        if self.position_steps != "target":
            demos += f", position actions stepping from the {self.position_steps}"
        default = self.execution == PAPER_EXECUTION
        execution = "" if default else f"; {execution_text(self.execution)}"
        return (
            f"{models}; {demos}, {self.train_steps} steps at "
            f"batch {self.batch_size} for every method"
            f"{f' from training seed {self.train_seed}' if self.train_seed else ''}, "
            f"{self.episodes} episodes per cell{execution}"
        )


_PROFILES = (
    Profile(
        name="micro",
        note="Smoke test of the whole pipeline (tests); its numbers mean nothing.",
        tasks=("tight_shaft",),
        demos_per_task=1,
        train_steps=3,
        batch_size=4,
        warmup_steps=1,
        ema_decay=0.0,
        episodes=1,
        max_steps=12,
        image_size=64,
        eval_workers=1,
        fit_frames=2,
        validation_demos=1,
        export_every=2,  # the snapshot path, tested
    ),
    Profile(
        name="quick",
        note=(
            "Proves the pipeline end to end in minutes on 2 CPU cores: 2 demos per task, "
            "a few dozen training steps, 1 episode per cell. Its success rates mean "
            "nothing about the methods; run `--profile full` for that."
        ),
        demos_per_task=2,
        train_steps=20,
        batch_size=8,
        warmup_steps=5,
        ema_decay=0.0,
        episodes=1,
        max_steps=60,
        image_size=64,
        fit_frames=8,
        validation_demos=1,
    ),
    Profile(
        name="full_flow",
        note=(
            "50 demonstrations per task, one model per method and task trained 6,000 "
            "steps (about 64 epochs), 20 episodes per cell on evaluation seeds disjoint "
            "from the demonstrations and from the validation seeds the recipe was "
            "chosen on."
        ),
        methods=(*ALL_METHODS, "tacvla_graded"),
        protocol="per_task",
        train_steps=6000,
        model_configs={m: "tiny-effnet" for m in TACVLA_FAMILY},
        model_overrides={
            **MODEL_OVERRIDES,
            **{m: (*MODEL_OVERRIDES[m], *FULL_TACVLA) for m in TACVLA_FAMILY},
        },
        export_every=1500,
    ),
)
PROFILES: dict[str, Profile] = {p.name: p for p in _PROFILES}
# `full_flow` on DART-style demonstrations (beyond the paper; see `Profile.demo_perturb_std` and
# the README's deviations): the same seeds, expert, budget and evaluation.
PROFILES["full_dart"] = dataclasses.replace(
    PROFILES["full_flow"],
    name="full_dart",
    note=(
        "`full_flow` with every method trained on DART-style demonstrations: the expert's "
        "free-space moves executed with 2 cm of Gaussian noise per step, its corrections "
        "recorded (the same 50 seeds per task and the same evaluation)."
    ),
    demo_perturb_std=0.02,
)
# `full_flow` with the cameras recorded losslessly (beyond the paper; see `Profile.lossless_video`
# and the README's deviations). Chosen on validation seeds for T4 alone: there the `full_flow`
# TacVLA recipe solved 16 and 14 of 20 at 4,500 and 6,000 steps on lossless demonstrations
# against 6 and 6 on AV1 ones; on T1 (DART data) and T3 it did not help
# (`results/learning/lossless/`, `results/learning/full_t4/`).
PROFILES["full_lossless"] = dataclasses.replace(
    PROFILES["full_flow"],
    name="full_lossless",
    note=(
        "`full_flow` with every demonstration's cameras stored losslessly (H.264 in RGB at CRF 0) "
        "instead of in LeRobot's AV1: the image methods train on the frames evaluation "
        "renders (the same seeds, expert, budget and evaluation)."
    ),
    lossless_video=True,
)
# `full_flow` on DART-style and losslessly recorded demonstrations at once, with training-only
# pad shifts for the TacVLA family (`tactile_shift_rows=3`; a no-op without tactile tokens;
# beyond the paper, see the README's deviations). Chosen on validation seeds for T2 alone,
# where neither change of data alone moved it: the `tactile_shift` recipe solved 1, 6, 5, 4
# of 20 at 1,500-6,000 steps on these demonstrations against 2, 0, 0, 0 on AV1 ones, and
# the `full_flow` TacVLA recipe on them 1, 0, 0, 0 (`results/learning/dart_lossless_t2_t3/`,
# `results/learning/tactile_shift/`); on T3 it solved 0 of 20 at every snapshot.
PROFILES["full_dart_lossless"] = dataclasses.replace(
    PROFILES["full_lossless"],
    name="full_dart_lossless",
    note=(
        "`full_flow` with every method trained on DART-style demonstrations (2 cm of Gaussian "
        "noise per step on the expert's free-space moves) whose cameras are stored "
        "losslessly, and the TacVLA family's pad images shifted a random 0-3 rows per "
        "training sample (the same seeds, expert, budget and evaluation)."
    ),
    demo_perturb_std=PROFILES["full_dart"].demo_perturb_std,
    model_overrides={
        **PROFILES["full_flow"].model_overrides,
        **{
            m: (*PROFILES["full_flow"].model_overrides[m], "tactile_shift_rows=3")
            for m in TACVLA_FAMILY
        },
    },
)
# `full_lossless` with training-only camera dropout for the TacVLA family (beyond the paper;
# `camera_blank_prob` in the README's deviations): each camera's frame black in a quarter of
# the training samples. Chosen on validation seeds for T4 with the front camera blocked,
# where `full_lossless`'s TacVLA solved 2 of 20 and the `camera_blank` recipe, the same
# training but for the dropout, 14, 3 and 12 at training seeds 0-2 (its raw weights at
# 6,000 steps; nominal 12, 2, 13 against 14; `results/learning/camera_blank_ema_t4*/`).
# The baselines keep their published recipes.
PROFILES["full_lossless_camera_blank"] = dataclasses.replace(
    PROFILES["full_lossless"],
    name="full_lossless_camera_blank",
    note=(
        "`full_lossless` with the TacVLA family's camera frames each replaced by a black "
        "one in a quarter of the training samples (the same seeds, expert, budget and "
        "evaluation)."
    ),
    model_overrides={
        **PROFILES["full_lossless"].model_overrides,
        **{
            m: (*PROFILES["full_lossless"].model_overrides[m], "camera_blank_prob=0.25")
            for m in TACVLA_FAMILY
        },
    },
)
# `full_lossless` with the TacVLA family's action expert regressing the chunk instead of
# flow matching, pad shifts and openpi's EMA of the weights (decay 0.99), on a 3,000-step
# schedule for every method (beyond the paper; `objective=regression` in the README's
# deviations). Chosen on validation seeds on the plain lossless data, where its flow twin
# (`tactile_shift_ema`, the same run but for the objective) solved 6, 5 and 18 of 20 on T1,
# T2 and T4 at 3,000 steps of 6,000 and the regression 15, 11, 18 (T3 5); on its own
# 3,000-step schedule (`tactile_shift_ema_regression_3k`) T1 10 and T2 9, level with the
# 6,000-step end point (12, 7) at half the training. `results/learning/regression_t*_plain/`,
# `regression_t3/`, `regression_t4/`.
PROFILES["full_lossless_regression"] = dataclasses.replace(
    PROFILES["full_lossless"],
    name="full_lossless_regression",
    note=(
        "`full_lossless` with the TacVLA family's action expert regressing the action chunk "
        "(one point of the flow) instead of flow matching, its pad images shifted a random "
        "0-3 rows per training sample and its weights exported as their EMA (decay 0.99), "
        "every method trained 3,000 steps (about 32 epochs; the same seeds, expert and "
        "evaluation)."
    ),
    train_steps=3000,
    ema_decays={m: 0.99 for m in TACVLA_FAMILY},
    model_overrides={
        **PROFILES["full_flow"].model_overrides,
        **{
            m: (
                *PROFILES["full_flow"].model_overrides[m],
                "tactile_shift_rows=3",
                "objective=regression",
            )
            for m in TACVLA_FAMILY
        },
    },
)
# `full_lossless_regression`'s data and trained models, every method evaluated with the
# contact-aware execution (`CONTACT_AWARE`; beyond the paper, the README's "Beyond the paper:
# contact-aware execution"). Its evaluations share that profile's cache: no stage but the
# evaluation runs again.
PROFILES["full_contact_aware"] = dataclasses.replace(
    PROFILES["full_lossless_regression"],
    name="full_contact_aware",
    note=(
        "`full_lossless_regression`'s models, every method evaluated with contact-aware "
        "execution: while the pad feels nothing the policy re-plans after every action and "
        "the arm follows ACT's temporal ensemble of those chunks; in contact each chunk runs "
        "its execute_steps actions (the same models, seeds and cells)."
    ),
    execution=CONTACT_AWARE,
    models_from="full_lossless_regression",
)
# The benchmark (`tacvla benchmark --profile full`): the same models again, every method
# evaluated with `MEDIAN_ENSEMBLE` (beyond the paper). Named `full_median_ensemble` until
# stop 41; the `full` of before, the first per-task recipe, is `full_flow`.
PROFILES["full"] = dataclasses.replace(
    PROFILES["full_contact_aware"],
    name="full",
    note=(
        "`full_lossless_regression`'s models, every method evaluated with a re-plan after "
        "every action and each action the weighted median of the overlapping chunks' "
        "predictions for it (a temporal ensemble; the same models, seeds and cells)."
    ),
    execution=MEDIAN_ENSEMBLE,
)
# `full` on demonstrations and evaluations whose position actions step from the hand's
# measured position instead of the controller's target (beyond the paper;
# `results/diagnosis/windup/`: dropping the position steps that wind the target up behind
# the locked T3 shaft lifted `full`'s TacVLA models from 43 to 58 of 80 validation
# episodes). New demonstrations (the expert steps from the hand too) and new models in a
# cache of its own; training seeds 1-5 beside seed 0's in it.
PROFILES["full_hand_steps"] = dataclasses.replace(
    PROFILES["full"],
    name="full_hand_steps",
    note=(
        "`full` with every position action, the expert's and the policies', stepping from "
        "the hand's measured position instead of the controller's target (new "
        "demonstrations of the same seeds, the same recipe, execution and cells)."
    ),
    models_from=None,
    position_steps="hand",
)
# The benchmark's models again at training seeds 1-5 (models, evaluations and fits in the
# shared cache's `*_seed<S>/` folders; the same data, recipe, execution and cells), and
# `full_hand_steps`'s.
for _seed in range(1, 6):
    PROFILES[f"full_seed{_seed}"] = dataclasses.replace(
        PROFILES["full"],
        name=f"full_seed{_seed}",
        note=(
            f"`full` with every model trained again from training seed {_seed} (the same "
            "demonstrations, recipe, execution, seeds and cells)."
        ),
        train_seed=_seed,
    )
    PROFILES[f"full_hand_steps_seed{_seed}"] = dataclasses.replace(
        PROFILES["full_hand_steps"],
        name=f"full_hand_steps_seed{_seed}",
        note=f"`full_hand_steps` with every model trained from training seed {_seed}.",
        models_from="full_hand_steps",
        train_seed=_seed,
    )
del _seed
