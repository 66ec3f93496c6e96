"""`tacvla eval`: success rates of one policy on the simulated tasks, per condition.

    tacvla eval outputs/train/policy --tasks tight_shaft in_box \\
        --conditions nominal block_camera --episodes 20
    tacvla eval --remote ws://robot-pc:8000 --tasks in_box --conditions human_disturbance
    tacvla eval outputs/train/policy --open-loop data/in_box    # fit on recorded frames

Writes to `--output-dir`: `episodes.jsonl` (one record per episode; a rerun resumes),
`results.md` (k/N with 95% Wilson intervals per condition), `cells.json`, `conditions.png`
(grouped bars per task, nominal vs each other condition) and `videos/`. With `--open-loop`
it rolls nothing out and writes `open_loop.json`: the policy's action error on recorded
frames of those datasets (`tacvla.evaluate.open_loop`).
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import tyro

from tacvla.evaluate.report import Cell, cells_from_records, plot_condition_bars, success_table
from tacvla.evaluate.rollout import EpisodeRecord, run_episode
from tacvla.evaluate.runner import EvalPlan, PolicySource, default_workers, evaluate
from tacvla.evaluate.wilson import wilson_interval
from tacvla.serve.broker import ChunkExecution
from tacvla.task_facts import TASK_IDS

__all__ = [
    "Cell",
    "EpisodeRecord",
    "EvalPlan",
    "PolicySource",
    "cells_from_records",
    "evaluate",
    "main",
    "run_episode",
    "wilson_interval",
    "write_report",
]


@dataclass(frozen=True)
class EvalArgs:
    """Evaluate a policy folder or a remote policy server."""

    policy: tyro.conf.Positional[str | None] = None
    """Exported policy folder (`<train output>/policy`)."""
    remote: str | None = None
    """ws://HOST:PORT of a running `tacvla serve` instead of a folder."""
    api_key: str | None = None
    """key for --remote; visible in `ps`: prefer --api-key-file or TACVLA_API_KEY"""
    api_key_file: str | None = None
    """file whose first line is the key for --remote"""
    tasks: tuple[str, ...] = TASK_IDS
    conditions: tuple[str, ...] = ("nominal",)
    """Any of nominal, block_camera, human_disturbance, dim_light."""
    episodes: int = 20
    seed_start: int | None = None
    """First evaluation seed; None: `tacvla.data.seeds.EVAL_SEED_START` (disjoint from demos)."""
    execute_steps: int | None = None
    commit_steps: int = 0
    """TacVLA: start each re-planned chunk with this many actions the last chunk planned and
    did not run (prefix-conditioned sampling; beyond the paper). 0: openpi's broker."""
    free_steps: int | None = None
    """Re-plan after this many actions of a chunk inferred while the pad feels no contact (the
    task's pad rule), after --execute-steps of one inferred in contact: closed-loop reaching
    (beyond the paper; every method alike). None: --execute-steps always."""
    ensemble: float | None = None
    """With --free-steps 1: each free-space action is ACT's temporal ensemble of the chunks
    inferred since contact ended, weights exp(-m * i), i = 0 the oldest (m = this; ACT's 0.01);
    with --execute-steps 1 (no --free-steps), every action is."""
    ensemble_statistic: Literal["mean", "median"] = "mean"
    """The ensemble's weighted mean (ACT's) or weighted median, per action dimension."""
    ensemble_window: int | None = None
    """The ensemble's newest chunks only, at most this many (None: every chunk whose plan
    reaches the step, ACT's)."""
    ensemble_fresh_dims: tuple[int, ...] = ()
    """Action dimensions the ensemble takes from the newest chunk instead (6: the simulated
    arm's gripper)."""
    sampling_noise_scale: float | None = None
    """TacVLA: start the flow from this times N(0, I); None: the trained config's scale."""
    max_steps: int | None = None
    workers: int | None = None
    """Evaluation processes; None: one per core for a policy folder, 1 for --remote."""
    videos: int = 2
    """Rollout videos (with the tactile overlay): the first seed of the first N cells."""
    image_size: int = 96
    position_steps: str | None = None
    """Where each position action starts: the controller's "target" or the "hand"'s measured
    position (beyond the paper). None: as the policy's demonstrations were recorded
    (`tacvla collect --position-steps`), which its export records; the target for a policy
    exported before it did, or a --remote one."""
    output_dir: str = "outputs/eval"
    open_loop: tuple[str, ...] = ()
    """LeRobot v3 datasets: score the policy's predicted actions on their recorded frames
    instead of rolling out (tells "never fit the demos" from "drifts when acting")."""
    open_loop_frames: int = 64


def eval_seeds(episodes: int, seed_start: int | None = None) -> tuple[int, ...]:
    """The fixed evaluation seeds: `episodes` consecutive ones from `EVAL_SEED_START`."""
    if seed_start is None:
        from tacvla.data.seeds import EVAL_SEED_START

        seed_start = EVAL_SEED_START
    return tuple(range(seed_start, seed_start + episodes))


def write_report(cells: list[Cell], output_dir: Path, methods: list[str]) -> Path:
    """`results.md`, `cells.json` and `conditions.png` for `cells`; returns results.md."""
    conditions = list(dict.fromkeys(c.condition for c in cells))
    sections = ["# Evaluation", ""]
    for condition in conditions:
        sections += [f"## {condition}", "", success_table(cells, condition, methods), ""]
    sections.append("Cells read k/N, rate, [95% Wilson interval] in percent.")
    (output_dir / "results.md").write_text("\n".join(sections) + "\n")
    (output_dir / "cells.json").write_text(json.dumps([asdict(c) for c in cells], indent=2))
    others = [c for c in conditions if c != "nominal"]
    if "nominal" in conditions and others:
        tasks = list(dict.fromkeys(c.task for c in cells))
        for other in others:
            name = "conditions.png" if other == others[0] else f"conditions_{other}.png"
            plot_condition_bars(cells, output_dir / name, methods, ("nominal", other), tasks)
    return output_dir / "results.md"


def main(argv: list[str] | None = None) -> None:
    args = tyro.cli(EvalArgs, args=sys.argv[1:] if argv is None else argv)
    if args.open_loop:
        _open_loop_main(args)
        return
    from tacvla.serve.protocol import resolve_api_key

    api_key = resolve_api_key(args.api_key, args.api_key_file)
    source = PolicySource(
        checkpoint=args.policy,
        remote=args.remote,
        api_key=api_key,
        sampling_noise_scale=args.sampling_noise_scale,
    )
    seeds = eval_seeds(args.episodes, args.seed_start)
    jobs = len(args.tasks) * len(args.conditions) * len(seeds)
    workers = args.workers or (1 if args.remote else default_workers(jobs))
    plan = EvalPlan(
        tasks=args.tasks,
        conditions=args.conditions,
        seeds=seeds,
        commit_steps=args.commit_steps,
        execution=ChunkExecution(
            execute_steps=args.execute_steps,
            free_steps=args.free_steps,
            ensemble=args.ensemble,
            statistic=args.ensemble_statistic,
            window=args.ensemble_window,
            fresh_dims=args.ensemble_fresh_dims,
        ),
        max_steps=args.max_steps,
        image_size=args.image_size,
        position_steps=args.position_steps,
        workers=workers,
        videos=args.videos,
    )
    output = Path(args.output_dir)
    records = evaluate(source, plan, output)
    cells = cells_from_records(records)
    report = write_report(cells, output, list(dict.fromkeys(c.method for c in cells)))
    print(report.read_text())
    failed = [r for r in records if r.failure is not None]
    if failed:  # counted as failures above; said here so they are not read as policy skill
        print(
            f"warning: {len(failed)} of {len(records)} episodes ended early: {failed[0].failure}",
            file=sys.stderr,
        )


def _open_loop_main(args: EvalArgs) -> None:
    from tacvla.evaluate.open_loop import method_open_loop_fit
    from tacvla.methods import load_exported

    if args.policy is None:
        raise SystemExit("--open-loop scores a policy folder; a --remote policy is not supported")
    method, model = load_exported(args.policy)
    fit = method_open_loop_fit(
        method,
        model,
        args.open_loop,
        frames=args.open_loop_frames,
        execute_steps=args.execute_steps,
    )
    output = Path(args.output_dir)
    output.mkdir(parents=True, exist_ok=True)
    (output / "open_loop.json").write_text(json.dumps(asdict(fit), indent=2) + "\n")
    scores = ", ".join("-" if v is None else f"{v:.2f}" for v in fit.relative_mse)
    print(
        f"{method.name}: open-loop relative MSE {fit.mean:.3f} over {fit.frames} frames "
        f"(per action dim: {scores}; 0 = exact, 1 = no better than the mean action)"
    )
