"""`tacvla benchmark --merge REPORT ...`: one `results/<profile>/` from the reports of partial
runs. On two cores a whole profile runs as many partial runs (a task or a few methods each,
over several sessions and caches), each writing its own report; merging takes every cell,
fit and stage commit from the report that ran it, and refuses two reports that disagree."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from tacvla.benchmark.profiles import Profile
from tacvla.benchmark.report import SUMMARY_FILE, Evidence, Fit, render
from tacvla.evaluate.report import read_records
from tacvla.evaluate.rollout import EpisodeRecord
from tacvla.evaluate.runner import EPISODES_FILE


def merge_reports(profile: Profile, reports: Sequence[Path], out: Path, command: str) -> Path:
    """Write `out/` from `reports` (folders a `tacvla benchmark` run of `profile` wrote)."""
    if not reports:
        raise ValueError("--merge needs at least one report folder")
    cells = set(profile.cells())
    records: dict[tuple[str, str, str], tuple[Path, list[EpisodeRecord]]] = {}
    fits: dict[tuple[str, str], tuple[Path, Fit]] = {}
    commits: dict[str, dict[str, Path]] = {}  # stage -> commit -> the first report saying so
    sources: list[dict[str, object]] = []
    for report in reports:
        summary = _read_summary(report, profile)
        by_cell: dict[tuple[str, str, str], list[EpisodeRecord]] = {}
        for record in read_records(report / EPISODES_FILE):
            if record.method in profile.methods and (record.task, record.condition) in cells:
                by_cell.setdefault(record.cell, []).append(record)
        for cell, cell_records in by_cell.items():
            if cell in records and _outcomes(records[cell][1]) != _outcomes(cell_records):
                raise ValueError(
                    f"{report} and {records[cell][0]} hold different episodes of "
                    f"{'/'.join(cell)}: merge only one of them"
                )
            records.setdefault(cell, (report, cell_records))
        for fit in (Fit(**f) for f in summary["fits"]):
            key = (fit.method, fit.task)
            if fit.method not in profile.methods or fit.task not in profile.tasks:
                continue
            if key in fits and fits[key][1] != fit:
                raise ValueError(
                    f"{report} and {fits[key][0]} hold different fits of {'/'.join(key)}: "
                    "merge only one of them"
                )
            fits.setdefault(key, (report, fit))
        for stage, commit in summary["stage_commits"].items():
            commits.setdefault(stage, {}).setdefault(commit, report)
        sources.append(
            {
                "report": report.as_posix(),
                "command": summary["command"],
                "commit": summary["commit"],
            }
        )
    if not records:
        raise ValueError(f"no episode of profile {profile.name!r}'s cells in {list(reports)}")
    evidence = Evidence(
        records=[r for _, cell_records in records.values() for r in cell_records],
        fits=[fit for _, fit in fits.values()],
        stage_commits=_stage_commits(commits),
        timing=f"Assembled from {len(reports)} reports of partial runs (Sources, below)",
        wall_s=None,
        sources=sources,
    )
    return render(profile, evidence, out, command)


def _read_summary(report: Path, profile: Profile) -> dict:
    path = report / SUMMARY_FILE
    if not path.is_file() or not (report / EPISODES_FILE).is_file():
        raise ValueError(
            f"{report} is not a benchmark report (no {SUMMARY_FILE} and {EPISODES_FILE})"
        )
    summary = json.loads(path.read_text())
    if summary.get("profile") != profile.name:
        raise ValueError(
            f"{report} reports profile {summary.get('profile')!r}, not {profile.name!r}"
        )
    if "fits" not in summary:
        raise ValueError(
            f"{path} has no `fits` (written before summary.json recorded them): rewrite the "
            "report with this version of `tacvla benchmark`"
        )
    return summary


def _outcomes(records: list[EpisodeRecord]) -> dict[int, bool]:
    return {r.seed: r.success for r in records}


def _stage_commits(commits: dict[str, dict[str, Path]]) -> dict[str, str]:
    # A stage two reports ran at different commits (the same dataset collected in two
    # caches, say) is listed once per report, so the provenance table shows both.
    merged: dict[str, str] = {}
    for stage, by_commit in commits.items():
        if len(by_commit) == 1:
            merged[stage] = next(iter(by_commit))
        else:
            merged.update({f"{stage} ({report.as_posix()})": c for c, report in by_commit.items()})
    return merged
