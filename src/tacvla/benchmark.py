"""`tacvla benchmark --profile quick|full|micro`: collect demonstrations, train every method,
evaluate every cell and write the paper's tables to `results/<profile>/`.

Stages (each cached under `cache/benchmark/<profile>/`, resumable after a kill):
    collect   one LeRobot v3 dataset per task (scripted expert, demo seeds from DEMO_SEED_START);
              `tacvla.data.collect` resumes mid-way by itself; plus a few held-out
              demonstrations per task (seeds from VALIDATION_SEED_START), never trained on
    train     one model per method over all tasks (protocol `multi_task`), or one per method
              and task (`per_task`, the paper's protocol); the loop resumes from its checkpoint
    eval      every (method, task, condition) cell on eval seeds from EVAL_SEED_START (disjoint
              from the demos); resumes per episode from `episodes.jsonl`
    fit       each trained policy's open-loop action error per task on its training
              demonstrations and on the held-out ones (`tacvla.evaluate.open_loop`): whether
              a failure is underfitting, failing to generalize, or drift
    report    Table I (all methods, nominal), Table II (the ablation), the block-camera table and
              figure, the human-disturbance recovery rate, the fit table, `summary.json` and
              every episode record (`episodes.jsonl`)
A stage is skipped when its done-marker exists. Every method gets the same datasets, steps
and batch size; only the ablated part differs. No setting is tuned on evaluation seeds.
Each done-marker records the commit (`-dirty` for uncommitted code) its stage finished at,
and `stage_commits.json` every commit a stage ran at; the report lists them and says when
they differ, and `--require-clean` refuses to mix them. Markers written before this was
recorded still resume (reported as "commit not recorded").
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import tyro

from tacvla.evaluate import EvalPlan, PolicySource, eval_seeds, evaluate
from tacvla.evaluate.report import (
    Cell,
    cells_from_records,
    plot_condition_bars,
    read_records,
    success_table,
)
from tacvla.evaluate.runner import EPISODES_FILE
from tacvla.methods import get_method
from tacvla.provenance import git_commit
from tacvla.task_facts import DISASSEMBLY_TASKS, TASK_FACTS, TASK_IDS

ALL_METHODS = ("tacvla", "no_gating", "no_tactile", "diffusion_policy", "dp3")
ABLATION_METHODS = ("tacvla", "no_gating", "no_tactile")
COSTS_FILE = "costs.json"  # measured per-unit costs, kept across profiles for estimates
STAGE_SECONDS_FILE = "stage_seconds.json"  # per profile: seconds each stage ran, all invocations
STAGE_COMMITS_FILE = "stage_commits.json"  # per profile: the commits each stage ran at, in order
NOT_RECORDED = "commit not recorded"  # a stage finished before markers held their commit
# Diffusion Policy samples with DDIM in 10 steps instead of its published DDPM 100 (the same
# trained model): 100 denoising steps cost ~10x more per chunk, which 2 CPU cores cannot
# afford over hundreds of evaluation episodes. DP3 already samples with DDIM 10.
# The simulator's state is 17-D; TacVLA's padded state width must hold it.
MODEL_OVERRIDES: dict[str, tuple[str, ...]] = {
    "diffusion_policy": ("noise.scheduler=ddim", "noise.inference_steps=10"),
    **{m: ("max_state_dim=32",) for m in ("tacvla", "no_gating", "no_tactile")},
}


@dataclass(frozen=True)
class Profile:
    """One benchmark size. Cells: nominal for every task, block_camera for the disassembly
    tasks (the paper's figure), human_disturbance for in_box, plus `extra_conditions`."""

    name: str
    note: str
    tasks: tuple[str, ...] = TASK_IDS
    methods: tuple[str, ...] = ALL_METHODS
    demos_per_task: int = 50
    train_steps: int = 3000
    batch_size: int = 32
    warmup_steps: int = 100
    # The TacVLA family trains from scratch here (no pi05_base offline), so it needs a higher
    # peak than pi0.5's fine-tuning 2.5e-5; the baselines keep their published 1e-4.
    learning_rates: dict[str, float] = field(
        default_factory=lambda: {m: 3e-4 for m in ABLATION_METHODS}
    )
    ema_decay: float | None = None  # None: each method's default (EMA for the baselines)
    episodes: int = 20
    max_steps: int | None = None  # None: each task's own time limit
    image_size: int = 96
    protocol: Literal["multi_task", "per_task"] = "multi_task"
    extra_conditions: tuple[str, ...] = ()
    model_configs: dict[str, str] = field(default_factory=dict)  # method -> config name
    model_overrides: dict[str, tuple[str, ...]] = field(
        default_factory=lambda: dict(MODEL_OVERRIDES)
    )  # method -> KEY=VALUE overrides
    # One evaluation process by default: a spawned pool of 2 stalled twice on this 2-core
    # machine (a worker and a parent thread spinning for minutes, cause not found yet),
    # while one process runs an episode in about a second. `--eval-workers 2` opts in.
    eval_workers: int = 1
    fit_frames: int = 64  # demonstration frames per task for the open-loop fit
    validation_demos: int = 10  # held-out demonstrations per task for the open-loop fit

    def cells(self) -> list[tuple[str, str]]:
        """(task, condition) pairs evaluated for every method."""
        cells = [(task, "nominal") for task in self.tasks]
        cells += [(task, "block_camera") for task in self.tasks if task in DISASSEMBLY_TASKS]
        cells += [(task, "human_disturbance") for task in self.tasks if task == "in_box"]
        cells += [(task, cond) for cond in self.extra_conditions for task in self.tasks]
        return cells


PROFILES: dict[str, Profile] = {
    p.name: p
    for p in (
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
            name="full",
            note=(
                "50 demonstrations per task, one multi-task model per method, 20 episodes "
                "per cell on evaluation seeds disjoint from the demonstrations."
            ),
        ),
    )
}


@dataclass(frozen=True)
class BenchmarkArgs:
    """Run (or resume) a benchmark profile."""

    profile: str = "quick"
    """micro (tests), quick (the README's first command) or full."""
    protocol: Literal["multi_task", "per_task"] | None = None
    """Override the profile's training protocol."""
    methods: tuple[str, ...] | None = None
    """Override the profile's methods (a subset for a partial run)."""
    tasks: tuple[str, ...] | None = None
    """Override the profile's tasks (per-task caches share stages across task subsets; a
    multi-task cache written for other tasks is refused)."""
    eval_workers: int | None = None
    """Override the profile's number of evaluation processes."""
    cache_dir: str = "cache/benchmark"
    results_dir: str = "results"
    plan_only: bool = False
    """Print the plan and the time estimate, run nothing."""
    require_clean: bool = False
    """Refuse to run from uncommitted code, or to reuse finished stages of another commit
    (the report would mix code versions; without the flag it says so)."""


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    args = tyro.cli(BenchmarkArgs, args=argv)
    if args.profile not in PROFILES:
        raise SystemExit(f"unknown profile {args.profile!r}; expected one of {sorted(PROFILES)}")
    profile = PROFILES[args.profile]
    if args.protocol:
        profile = dataclasses.replace(profile, protocol=args.protocol)
    if args.methods:
        profile = dataclasses.replace(profile, methods=args.methods)
    if args.tasks:
        unknown = sorted(set(args.tasks) - set(TASK_IDS))
        if unknown:
            raise SystemExit(f"unknown task ids {unknown}; expected some of {list(TASK_IDS)}")
        profile = dataclasses.replace(profile, tasks=args.tasks)
    if args.eval_workers:
        profile = dataclasses.replace(profile, eval_workers=args.eval_workers)
    command = "tacvla benchmark " + shlex.join(argv)
    run_benchmark(
        profile,
        Path(args.cache_dir),
        Path(args.results_dir),
        command,
        args.plan_only,
        args.require_clean,
    )


def run_benchmark(
    profile: Profile,
    cache_root: Path,
    results_root: Path,
    command: str,
    plan_only: bool = False,
    require_clean: bool = False,
) -> Path | None:
    """Every stage of `profile`, skipping finished ones; returns `results/<profile>/`.
    `require_clean`: see `BenchmarkArgs.require_clean`."""
    started = time.perf_counter()
    cache = cache_root / profile.name
    available, skipped = _available_tasks(profile.tasks)
    profile = dataclasses.replace(profile, tasks=available)
    costs = _read_costs(cache_root)
    print(format_plan(profile, costs, skipped))
    if plan_only:
        return None
    _check_cache(profile, cache)
    if require_clean:
        _check_clean(profile, cache)
    datasets = {task: _collect(profile, cache, task, cache_root) for task in available}
    held_out = {task: _collect(profile, cache, task, cache_root, True) for task in available}
    for method in profile.methods:
        for unit, roots in _training_units(profile, datasets):
            policy = _train(profile, cache, method, unit, roots, cache_root)
            _evaluate(profile, cache, method, unit, policy, cache_root)
            for task, root in datasets.items():
                if unit in ("all", task):
                    _fit(profile, cache, method, task, policy, (root, held_out[task]))
    wall_s = time.perf_counter() - started
    return write_results(profile, cache, results_root / profile.name, command, wall_s, skipped)


# --- stages --------------------------------------------------------------------------------


def _collect(
    profile: Profile, cache: Path, task: str, root: Path, validation: bool = False
) -> Path:
    from tacvla.data.collect import CollectConfig, collect
    from tacvla.data.seeds import DEMO_SEED_START, VALIDATION_SEED_START

    folder, stage = ("validation", "validation") if validation else ("data", "collect")
    out = cache / folder / task
    if not _done(out):
        with _stage_clock(cache, f"{stage}/{task}"):
            report = collect(
                CollectConfig(
                    task=task,
                    episodes=profile.validation_demos if validation else profile.demos_per_task,
                    out=out,
                    seed_start=VALIDATION_SEED_START if validation else DEMO_SEED_START,
                    image_size=profile.image_size,
                    point_cloud=True,  # one dataset serves every method, DP3 included
                )
            )
        if report.saved:
            _record_cost(root, f"collect/{task}", report.seconds_per_episode)
        _mark_done(out)
    return out


def _unit_names(profile: Profile) -> list[str]:
    # "all" for one multi-task model, else one unit per task.
    return ["all"] if profile.protocol == "multi_task" else list(profile.tasks)


def _training_units(profile: Profile, datasets: dict[str, Path]) -> list[tuple[str, list[str]]]:
    # (unit name, dataset roots) for every model to train.
    return [
        (unit, [str(p) for task, p in datasets.items() if unit in ("all", task)])
        for unit in _unit_names(profile)
    ]


def _train(
    profile: Profile, cache: Path, method: str, unit: str, roots: list[str], root: Path
) -> Path:
    from tacvla.train import TrainConfig, train_on_datasets
    from tacvla.train.loop import POLICY_DIR
    from tacvla.train.metrics import read_metrics

    output = cache / "train" / method / unit
    if not _done(output):
        config = TrainConfig(
            method=method,
            model_config=profile.model_configs.get(method),
            model_override=profile.model_overrides.get(method, ()),
            datasets=tuple(roots),
            output_dir=str(output),
            steps=profile.train_steps,
            batch_size=profile.batch_size,
            lr=profile.learning_rates.get(method),
            warmup_steps=profile.warmup_steps,
            ema_decay=profile.ema_decay,
            save_every=max(1, min(500, profile.train_steps // 4)),
            log_every=max(1, min(10, profile.train_steps // 10)),
            resume=True,
        )
        with _stage_clock(cache, f"train/{method}/{unit}"):
            train_on_datasets(config)
        rates = [r["samples_per_s"] for r in read_metrics(output / "metrics.jsonl")[1:]]
        if rates:
            per_step = profile.batch_size / (sum(rates) / len(rates))
            _record_cost(root, f"train/{method}/batch{profile.batch_size}", per_step)
        _mark_done(output)
    return output / POLICY_DIR


def _evaluate(
    profile: Profile, cache: Path, method: str, unit: str, policy: Path, root: Path
) -> None:
    output = cache / "eval" / method
    marker = output / unit
    if _done(marker):
        return
    plan = EvalPlan(
        cells=tuple((t, c) for t, c in profile.cells() if unit in ("all", t)),
        seeds=eval_seeds(profile.episodes),
        max_steps=profile.max_steps,
        image_size=profile.image_size,
        workers=profile.eval_workers,
        method_label=method,
        videos=2,  # the first seed of the first two nominal cells
    )
    before = len(read_records(output / EPISODES_FILE))
    with _stage_clock(cache, f"eval/{method}/{unit}"):
        evaluate(PolicySource(checkpoint=str(policy)), plan, output)
    new = read_records(output / EPISODES_FILE)[before:]
    if new:  # a worker's seconds per control step (policy + simulation)
        seconds = sum(r.wall_s for r in new) / max(1, sum(r.steps for r in new))
        _record_cost(root, f"eval_step/{method}", seconds)
    _mark_done(marker)


def _fit(
    profile: Profile, cache: Path, method: str, task: str, policy: Path, data: tuple[Path, Path]
) -> None:
    # The open-loop fit on the (training, held-out) demonstrations of one task.
    from tacvla.evaluate.open_loop import method_open_loop_fit
    from tacvla.methods import load_exported

    output = cache / "fit" / method / f"{task}.json"
    cached = _read_json(output)
    if cached.get("frames_asked") == profile.fit_frames and "held_out" in cached:
        return
    record: dict[str, object] = {"frames_asked": profile.fit_frames, "commit": git_commit()}
    with _stage_clock(cache, f"fit/{method}/{task}"):
        spec, model = load_exported(policy)
        for split, root in zip(("train", "held_out"), data, strict=True):
            fit = method_open_loop_fit(spec, model, root, frames=profile.fit_frames)
            record[split] = {**dataclasses.asdict(fit), "mean": fit.mean}
    _write_json(output, record)


# --- report --------------------------------------------------------------------------------


def write_results(
    profile: Profile, cache: Path, out: Path, command: str, wall_s: float, skipped: list[str]
) -> Path:
    """Tables, the block-camera figure and `summary.json` from the cached episode records."""
    commit = git_commit()  # before writing: rewriting tracked results must not read as -dirty
    records = [
        r
        for method in profile.methods
        for r in read_records(cache / "eval" / method / EPISODES_FILE)
        if (r.task, r.condition) in profile.cells() and r.method == method
    ]
    cells = cells_from_records(records)
    staged, unclocked = _stage_seconds(profile, cache)
    stage_commits = _stage_commits(profile, cache)
    out.mkdir(parents=True, exist_ok=True)
    methods = list(profile.methods)
    ablation = [m for m in ABLATION_METHODS if m in methods]
    lines = [
        f"# TacVLA benchmark: profile `{profile.name}`",
        "",
        f"> {profile.note}",
        "",
        f"Protocol: {_protocol_text(profile)}. Command: `{command}`. Commit `{commit}`. "
        f"Stage time {staged / 60:.1f} min summed over every invocation, "
        f"{wall_s / 60:.1f} min in this one"
        + (
            f" (not clocked, run before the stage ledger: {', '.join(unclocked)})"
            if unclocked
            else ""
        )
        + ". Cells: k/N, rate, [95% Wilson interval] in percent.",
        "",
    ]
    lines += [
        "Deviations from the paper, forced by a 2-core CPU and no model hub: the TacVLA family "
        "is trained from scratch (no `pi05_base` weights offline) with the named model config "
        f"{profile.model_configs or '(method defaults: tiny, dp_small, dp3_small)'}, "
        f"learning rates {profile.learning_rates} (others: the method's own); "
        "Diffusion Policy samples with DDIM in 10 steps instead of "
        "DDPM 100. Overrides per method: "
        + "; ".join(f"{m}: {' '.join(o)}" for m, o in profile.model_overrides.items())
        + ".",
        "",
    ]
    if skipped:
        lines += [f"Tasks not yet in the simulator, skipped: {', '.join(skipped)}.", ""]
    lines += ["## Table I: success rate, nominal", "", success_table(cells, "nominal", methods)]
    lines += ["", "## Table II: ablation, nominal", "", success_table(cells, "nominal", ablation)]
    lines += ["", "## Front camera blocked", "", success_table(cells, "block_camera", methods)]
    lines += ["", "![block camera](block_camera.png)", ""]
    recovery = [c for c in cells if c.condition == "human_disturbance"]
    lines += ["## Human disturbance (in-box): recovery rate", ""]
    lines += [f"- {get_method(c.method).label}: {c.text()}" for c in recovery] or ["- not run"]
    for condition in profile.extra_conditions:
        lines += ["", f"## {condition}", "", success_table(cells, condition, methods)]
    lines += ["", *_fit_section(profile, cache)]
    lines += ["", *_provenance_section(stage_commits, commit)]
    (out / "results.md").write_text("\n".join(lines) + "\n")
    plot_condition_bars(cells, out / "block_camera.png", methods)
    summary = {
        "profile": profile.name,
        "commit": commit,
        "command": command,
        "wall_s": round(max(wall_s, staged), 1),
        "stage_commits": stage_commits,
        "cells": [_cell_json(c) for c in cells],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    with open(out / EPISODES_FILE, "w") as episodes:  # every record behind the tables
        episodes.writelines(json.dumps(dataclasses.asdict(r)) + "\n" for r in records)
    print((out / "results.md").read_text())
    return out


def _stage_seconds(profile: Profile, cache: Path) -> tuple[float, list[str]]:
    # (seconds the ledger holds for this profile's stages, finished stages it has no entry for)
    ledger = _read_json(cache / STAGE_SECONDS_FILE)
    finished = list(_finished_stages(profile, cache))
    mine = [
        k
        for k in ledger
        if k.startswith(("collect/", "validation/")) or k.split("/")[1] in profile.methods
    ]
    return sum(ledger[k] for k in mine), [k for k in finished if k not in ledger]


def _finished_stages(profile: Profile, cache: Path) -> dict[str, Path]:
    # stage name (as in the ledger) -> its done-marker, for this profile's finished stages
    paths = {f"collect/{t}": cache / "data" / t for t in profile.tasks}
    paths |= {f"validation/{t}": cache / "validation" / t for t in profile.tasks}
    paths |= {
        f"{stage}/{m}/{u}": cache / stage / m / u
        for m in profile.methods
        for u in _unit_names(profile)
        for stage in ("train", "eval")
    }
    return {stage: _marker(path) for stage, path in paths.items() if _done(path)}


def _stage_commits(profile: Profile, cache: Path) -> dict[str, str]:
    # The commit every finished stage (fit results included) was produced at; several when
    # a stage was resumed across commits (from the ledger), NOT_RECORDED for old markers.
    ledger = _read_json(cache / STAGE_COMMITS_FILE)
    commits = {}
    for stage, marker in _finished_stages(profile, cache).items():
        recorded = ledger.get(stage) or [_marker_commit(marker) or NOT_RECORDED]
        commits[stage] = ", ".join(recorded)
    for method in profile.methods:
        for task in profile.tasks:
            fit = _read_json(cache / "fit" / method / f"{task}.json")
            if fit:
                commits[f"fit/{method}/{task}"] = fit.get("commit", NOT_RECORDED)
    return commits


def _provenance_section(stage_commits: dict[str, str], report_commit: str) -> list[str]:
    # Which code every number came from, said plainly when the stages disagree.
    by_commit: dict[str, list[str]] = {}
    for stage, commit in stage_commits.items():
        by_commit.setdefault(commit, []).append(stage)
    lines = ["## Provenance", ""]
    if not by_commit:
        return [*lines, "No stage has finished."]
    if len(by_commit) == 1 and report_commit in by_commit and "-dirty" not in report_commit:
        return [*lines, f"Every stage ran at commit `{report_commit}`, as did this report."]
    lines.append(
        f"The stages come from {len(by_commit)} code version(s), this report from "
        f"`{report_commit}`: the numbers may mix code versions "
        "(`--require-clean` refuses that)."
    )
    lines += ["", "| commit | stages |", "|---|---|"]
    lines += [f"| `{c}` | {', '.join(stages)} |" for c, stages in by_commit.items()]
    return lines


def _check_clean(profile: Profile, cache: Path) -> None:
    # --require-clean: this code is committed, and every finished stage came from it.
    commit = git_commit()
    if commit.endswith("-dirty") or commit == "unknown":
        raise SystemExit(
            f"--require-clean: the code is at {commit!r}; commit your changes (or drop the flag)"
        )
    others = {s: c for s, c in _stage_commits(profile, cache).items() if c != commit}
    if others:
        listed = "; ".join(f"{s}: {c}" for s, c in sorted(others.items()))
        raise SystemExit(
            f"--require-clean: {cache} holds stages from other code than {commit} ({listed}); "
            "delete them (their folder and .done marker, or fit/*.json), pass another "
            "--cache-dir, or drop the flag to mix them (the report then lists the commits)"
        )


def _fit_section(profile: Profile, cache: Path) -> list[str]:
    # The open-loop fit table: one row per method, one column per task, each cell the mean
    # relative MSE on the training demonstrations / on the held-out ones.
    fits = {
        (method, task): fit
        for method in profile.methods
        for task in profile.tasks
        if "held_out" in (fit := _read_json(cache / "fit" / method / f"{task}.json"))
    }
    if not fits:
        return []
    frames = max(f["frames_asked"] for f in fits.values())
    lines = [
        "## Open-loop fit: training / held-out demonstrations",
        "",
        f"Mean relative MSE of the executed actions on up to {frames} recorded frames per "
        f"task, first on the training demonstrations, then on {profile.validation_demos} "
        "held-out ones per task (seeds from 500,000, never trained on). 0 reproduces the "
        "demonstration, 1 is no better than the mean action (`tacvla.evaluate.open_loop`). "
        "High on both: the policy never fit its data. Low on training, high on held-out: it "
        "memorized rather than generalized. Low on both with a failed rollout: it drifts once "
        "its own actions steer.",
        "",
        "| method | " + " | ".join(TASK_FACTS[t].label for t in profile.tasks) + " |",
        "|" + "---|" * (len(profile.tasks) + 1),
    ]
    for method in profile.methods:
        row = [fits.get((method, t)) for t in profile.tasks]
        if any(row):
            values = [
                "-" if f is None else f"{f['train']['mean']:.2f} / {f['held_out']['mean']:.2f}"
                for f in row
            ]
            lines.append(f"| {get_method(method).label} | " + " | ".join(values) + " |")
    return lines


def _cell_json(cell: Cell) -> dict[str, object]:
    return {
        "method": cell.method,
        "task": cell.task,
        "condition": cell.condition,
        "successes": cell.successes,
        "episodes": cell.episodes,
    }


def _protocol_text(profile: Profile) -> str:
    models = (
        "one model per method over all tasks"
        if profile.protocol == "multi_task"
        else ("one model per method and task (the paper's protocol)")
    )
    return (
        f"{models}; {profile.demos_per_task} demos per task, {profile.train_steps} steps at "
        f"batch {profile.batch_size} for every method, {profile.episodes} episodes per cell"
    )


# --- plan and cost estimate ----------------------------------------------------------------

# Used until a run on this machine has measured its own (REFERENCE section 7 and the first
# runs on 2 CPU cores): seconds per collected demo, per training step at batch 32, per
# control step of an evaluation episode.
DEFAULT_COSTS = {"collect": 3.0, "train": 0.5, "eval_step": 0.1}
LONGEST_EPISODE = 150  # steps; failed episodes run to their task's time limit


def format_plan(profile: Profile, costs: dict[str, float], skipped: list[str]) -> str:
    """The stages with their unit counts and an estimate from measured per-unit costs."""
    units = len(_unit_names(profile))
    cells = profile.cells()

    def mean_cost(prefix: str, default: float) -> float:
        found = [v for k, v in costs.items() if k.startswith(prefix)]
        return sum(found) / len(found) if found else default

    def step_cost(method: str) -> float:
        # Measured at some batch size b0: scale linearly to the profile's batch.
        measured = {
            int(k.rsplit("batch", 1)[1]): v
            for k, v in costs.items()
            if k.startswith(f"train/{method}/batch")
        }
        if not measured:
            return DEFAULT_COSTS["train"] * profile.batch_size / 32
        b0 = min(measured, key=lambda b: abs(b - profile.batch_size))
        return measured[b0] * profile.batch_size / b0

    collect_s = sum(
        mean_cost(f"collect/{t}", DEFAULT_COSTS["collect"]) * profile.demos_per_task
        for t in profile.tasks
    )
    train_s = {m: units * profile.train_steps * step_cost(m) for m in profile.methods}
    steps = profile.max_steps or LONGEST_EPISODE
    eval_s = {
        m: len(cells) * profile.episodes * steps
        * mean_cost(f"eval_step/{m}", DEFAULT_COSTS["eval_step"])
        / max(1, profile.eval_workers)
        for m in profile.methods
    }  # fmt: skip
    total = collect_s + sum(train_s.values()) + sum(eval_s.values())
    lines = [
        f"benchmark `{profile.name}`: {_protocol_text(profile)}",
        f"  tasks {', '.join(profile.tasks)}"
        + (f" (skipped: {', '.join(skipped)})" if skipped else ""),
        f"  collect  {len(profile.tasks)} x {profile.demos_per_task} demos"
        f" ~{collect_s / 60:.1f} min",
    ]
    for m in profile.methods:
        lines.append(
            f"  {m:<17} train {units} x {profile.train_steps} steps ~{train_s[m] / 60:.1f} min, "
            f"eval {len(cells)} cells x {profile.episodes} ~{eval_s[m] / 60:.1f} min"
        )
    lines.append(f"  estimated total ~{total / 60:.0f} min (finished stages are skipped)")
    return "\n".join(lines)


def _read_costs(root: Path) -> dict[str, float]:
    return _read_json(root / COSTS_FILE)


def _record_cost(root: Path, key: str, seconds: float) -> None:
    costs = _read_costs(root)
    # Keep the best measurement: a run sharing the cores with other jobs measures the load,
    # not the work, and would inflate every later estimate.
    costs[key] = round(min(seconds, costs.get(key, seconds)), 4)
    _write_json(root / COSTS_FILE, costs)


# --- helpers -------------------------------------------------------------------------------


def _available_tasks(tasks: tuple[str, ...]) -> tuple[tuple[str, ...], list[str]]:
    from tacvla.sim import TASKS

    return tuple(t for t in tasks if t in TASKS), [t for t in tasks if t not in TASKS]


def _check_cache(profile: Profile, cache: Path) -> None:
    # Stages are cached by name only: refuse a cache that a differently configured profile
    # wrote rather than mix its stages with ours. Methods may differ (partial runs share), and
    # so may the number of evaluation workers (it changes speed, not results) and the open-loop
    # frame count and held-out demonstrations (they feed only the fit, which checks its own
    # count). Under the per-task protocol every
    # stage belongs to one task, so runs over different task subsets share a cache too.
    ignored = ["methods", "eval_workers", "fit_frames", "validation_demos"]
    if profile.protocol == "per_task":
        ignored.append("tasks")
    settings = {k: v for k, v in dataclasses.asdict(profile).items() if k not in ignored}
    stamp = cache / "profile.json"
    text = json.dumps(settings, indent=2, sort_keys=True)
    if stamp.is_file() and stamp.read_text() != text:
        raise SystemExit(
            f"{cache} was written by a different `{profile.name}` configuration (see "
            f"{stamp}); delete it or pass another --cache-dir"
        )
    cache.mkdir(parents=True, exist_ok=True)
    stamp.write_text(text)


def _read_json(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def _write_json(path: Path, data: dict) -> None:
    # Atomic: a kill mid-write leaves the previous file, never a torn one.
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)


@contextmanager
def _stage_clock(cache: Path, stage: str) -> Iterator[None]:
    # Adds the stage's seconds to the ledger even when it is interrupted, so a stage resumed
    # over several invocations is counted in full and the summary's wall time spans them all.
    started = time.perf_counter()
    try:
        yield
    finally:
        ledger = _read_json(cache / STAGE_SECONDS_FILE)
        ledger[stage] = round(ledger.get(stage, 0.0) + time.perf_counter() - started, 1)
        _write_json(cache / STAGE_SECONDS_FILE, ledger)
        commits, commit = _read_json(cache / STAGE_COMMITS_FILE), git_commit()
        if commit not in commits.setdefault(stage, []):
            commits[stage].append(commit)
        _write_json(cache / STAGE_COMMITS_FILE, commits)


def _marker(path: Path) -> Path:
    return path.with_name(path.name + ".done")


def _done(path: Path) -> bool:
    return _marker(path).is_file()


def _mark_done(path: Path) -> None:
    # JSON with the commit the stage finished at; markers written before held a bare time.
    finished = {"finished": time.strftime("%Y-%m-%dT%H:%M:%S"), "commit": git_commit()}
    _write_json(_marker(path), finished)


def _marker_commit(marker: Path) -> str | None:
    try:
        return json.loads(marker.read_text()).get("commit")
    except (json.JSONDecodeError, AttributeError):  # an old marker: a timestamp line
        return None
