"""`results/<profile>/`: the paper's tables, the block-camera figure, the open-loop fit
table, the provenance of every stage, `summary.json` and every episode record."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from tacvla import provenance
from tacvla.benchmark.cache import read_json, stage_commits, stage_seconds
from tacvla.benchmark.profiles import ABLATION_METHODS, Profile
from tacvla.evaluate.report import (
    Cell,
    cells_from_records,
    plot_condition_bars,
    read_records,
    success_table,
)
from tacvla.evaluate.rollout import EpisodeRecord
from tacvla.evaluate.runner import EPISODES_FILE
from tacvla.methods import get_method
from tacvla.task_facts import TASK_FACTS

SUMMARY_FILE = "summary.json"


@dataclass(frozen=True)
class Fit:
    """One policy's open-loop fit on one task: the mean relative MSE of its actions on its
    training demonstrations and on held-out ones (`tacvla.evaluate.open_loop`)."""

    method: str
    task: str
    train: float
    held_out: float


@dataclass(frozen=True)
class Evidence:
    """Everything a report is written from: the episodes, the fits and the commit of every
    stage, plus a sentence on how long the stages took."""

    records: list[EpisodeRecord]
    fits: list[Fit]
    stage_commits: dict[str, str]
    timing: str
    wall_s: float | None
    # Merged reports only: each source report's folder, command and commit.
    sources: list[dict[str, object]] = field(default_factory=list)


def write_results(
    profile: Profile, cache: Path, out: Path, command: str, wall_s: float, skipped: list[str]
) -> Path:
    """Tables, the block-camera figure and `summary.json` from the cached episode records."""
    records = [
        r
        for method in profile.methods
        for r in read_records(cache / profile.eval_stage / method / EPISODES_FILE)
        if (r.task, r.condition) in profile.cells() and r.method == method
    ]
    staged, unclocked = stage_seconds(profile, cache)
    timing = (
        f"Stage time {staged / 60:.1f} min summed over every invocation and stage (stages "
        "that ran side by side in the worker pool each count), "
        f"{wall_s / 60:.1f} min in this one"
        + (
            f" (not clocked, run before the stage ledger: {', '.join(unclocked)})"
            if unclocked
            else ""
        )
    )
    evidence = Evidence(
        records,
        _cached_fits(profile, cache),
        stage_commits(profile, cache),
        timing,
        round(max(wall_s, staged), 1),
    )
    return render(profile, evidence, out, command, skipped)


def render(
    profile: Profile, evidence: Evidence, out: Path, command: str, skipped: Sequence[str] = ()
) -> Path:
    """Write `out/` (results.md, block_camera.png, summary.json, episodes.jsonl)."""
    # Before writing: rewriting tracked results must not read as -dirty.
    commit = provenance.git_commit()
    cells = cells_from_records(evidence.records)
    out.mkdir(parents=True, exist_ok=True)
    methods = list(profile.methods)
    ablation = [m for m in ABLATION_METHODS if m in methods]
    lines = [
        f"# TacVLA benchmark: profile `{profile.name}`",
        "",
        f"> {profile.note}",
        "",
        f"Protocol: {profile.protocol_text()}. Command: `{command}`. Commit `{commit}`. "
        f"{evidence.timing}. Cells: k/N, rate, [95% Wilson interval] in percent.",
        "",
    ]
    ema = (
        f"EMA decays {profile.ema_decays} (others: the method's own); "
        if profile.ema_decays
        else ""
    )
    lines += [
        "Deviations from the paper, forced by a 2-core CPU and no model hub: the TacVLA family "
        "is trained from scratch (no `pi05_base` weights offline) with the named model config "
        f"{profile.model_configs or '(method defaults: tiny, dp_small, dp3_small)'}, "
        f"learning rates {profile.learning_rates} (others: the method's own); {ema}"
        "Diffusion Policy samples with DDPM strided to 10 steps instead of "
        "100. Overrides per method: "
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
    lines += ["", *_fit_section(profile, evidence.fits)]
    if evidence.sources:
        lines += ["", *_sources_section(evidence.sources)]
    lines += ["", *_provenance_section(evidence.stage_commits, commit)]
    (out / "results.md").write_text("\n".join(lines) + "\n")
    plot_condition_bars(cells, out / "block_camera.png", methods)
    summary: dict[str, object] = {
        "profile": profile.name,
        "commit": commit,
        "command": command,
        "wall_s": evidence.wall_s,
        "stage_commits": evidence.stage_commits,
        "cells": [_cell_json(c) for c in cells],
        "fits": [dataclasses.asdict(f) for f in evidence.fits],
    }
    if evidence.sources:
        summary["sources"] = evidence.sources
    (out / SUMMARY_FILE).write_text(json.dumps(summary, indent=2) + "\n")
    with open(out / EPISODES_FILE, "w") as episodes:  # every record behind the tables
        episodes.writelines(json.dumps(dataclasses.asdict(r)) + "\n" for r in evidence.records)
    print((out / "results.md").read_text())
    return out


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


def _sources_section(sources: list[dict[str, object]]) -> list[str]:
    lines = [
        "## Sources",
        "",
        "This report is assembled from the reports of partial runs below (`tacvla benchmark "
        "--merge`); each cell, fit and stage comes from the one that ran it. Each report's "
        "own summary.json gives its stage time.",
        "",
        "| report | command | commit |",
        "|---|---|---|",
    ]
    lines += [f"| `{s['report']}` | `{s['command']}` | `{s['commit']}` |" for s in sources]
    return lines


def _cached_fits(profile: Profile, cache: Path) -> list[Fit]:
    return [
        Fit(method, task, fit["train"]["mean"], fit["held_out"]["mean"])
        for method in profile.methods
        for task in profile.tasks
        if "held_out" in (fit := read_json(cache / profile.fit_stage / method / f"{task}.json"))
    ]


def _fit_section(profile: Profile, fits: list[Fit]) -> list[str]:
    # The open-loop fit table: one row per method, one column per task, each cell the mean
    # relative MSE on the training demonstrations / on the held-out ones.
    by_key = {(f.method, f.task): f for f in fits}
    if not by_key:
        return []
    lines = [
        "## Open-loop fit: training / held-out demonstrations",
        "",
        f"Mean relative MSE of the executed actions on up to {profile.fit_frames} recorded "
        f"frames per task, first on the training demonstrations, then on "
        f"{profile.validation_demos} held-out ones per task (seeds from 500,000, never trained "
        "on). 0 reproduces the demonstration, 1 is no better than the mean action "
        "(`tacvla.evaluate.open_loop`). High on both: the policy never fit its data. Low on "
        "training, high on held-out: it memorized rather than generalized. Low on both with a "
        "failed rollout: it drifts once its own actions steer.",
        "",
        "| method | " + " | ".join(TASK_FACTS[t].label for t in profile.tasks) + " |",
        "|" + "---|" * (len(profile.tasks) + 1),
    ]
    for method in profile.methods:
        row = [by_key.get((method, t)) for t in profile.tasks]
        if any(row):
            values = ["-" if f is None else f"{f.train:.2f} / {f.held_out:.2f}" for f in row]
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
