"""`tacvla benchmark`'s arguments: a profile, optionally narrowed to some methods or tasks."""

from __future__ import annotations

import dataclasses
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

from tacvla.benchmark.merge import merge_reports
from tacvla.benchmark.profiles import PROFILES
from tacvla.benchmark.stages import run_benchmark
from tacvla.task_facts import TASK_IDS


@dataclass(frozen=True)
class BenchmarkArgs:
    """Run (or resume) a benchmark profile."""

    profile: str = "quick"
    """micro (tests), quick (the README's first command), full (the benchmark:
    full_lossless_regression's models run with the median temporal ensemble; full_seed1
    to full_seed5: its models trained again from that seed), or an earlier profile:
    full_flow (the first per-task recipe), on DART-style (full_dart), losslessly recorded
    (full_lossless) or both, with pad shifts (full_dart_lossless), demonstrations;
    full_lossless_camera_blank adds camera dropout for the TacVLA family,
    full_lossless_regression its regression objective; full_contact_aware evaluates
    full_lossless_regression's models with contact-aware execution."""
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
    merge: tuple[str, ...] | None = None
    """Run no stage: write results/<profile>/ from these reports of partial runs of the
    profile (folders holding summary.json and episodes.jsonl), refusing two that disagree."""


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
    if args.merge:
        reports = [Path(r) for r in args.merge]
        merge_reports(profile, reports, Path(args.results_dir) / profile.name, command)
        return
    run_benchmark(
        profile,
        Path(args.cache_dir),
        Path(args.results_dir),
        command,
        args.plan_only,
        args.require_clean,
    )
