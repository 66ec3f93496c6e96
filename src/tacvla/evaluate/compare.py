"""`tacvla compare`: success rates of several evaluations side by side, with exact tests.

    tacvla compare outputs/eval/tacvla outputs/eval/no_tactile
    tacvla compare seed0=runs/a/eval seed1=runs/b/eval --first 20 --json compare.json

Each source is an `episodes.jsonl` or a folder holding one (`tacvla eval --output-dir`, a
benchmark's `results/<profile>/`, a recipe snapshot's evaluation folder). Cells are
(label, task, condition); the label is the records' method unless `LABEL=PATH` names it.
Every two cells of one task and condition are compared by Fisher's exact test (the
episodes as independent samples) and, over the seeds both rolled out, by the exact
McNemar test (the same seeds paired; `tacvla.evaluate.significance`). Where three or more
cells share a task and condition (training seeds of one recipe, say), one exact test asks
whether a single success rate could have produced them all.
"""

from __future__ import annotations

import itertools
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import tyro

from tacvla.evaluate.report import CONDITION_LABELS, read_records
from tacvla.evaluate.significance import fisher_exact, mcnemar_exact, one_rate_exact
from tacvla.evaluate.wilson import wilson_interval
from tacvla.provenance import write_result_json

CellKey = tuple[str, str, str]  # (label, task, condition)


@dataclass(frozen=True)
class CompareArgs:
    """Success rates of several evaluations side by side, with exact tests between them."""

    sources: tyro.conf.Positional[tuple[str, ...]]
    """`[LABEL=]PATH`: an episodes.jsonl or a folder holding one. LABEL names every record of
    PATH (default: each record's method)."""
    first: int | None = None
    """Keep each cell's N lowest seeds (a benchmark's 20 are the first 20 of a longer run
    from the same seed start)."""
    json: Path | None = None


@dataclass(frozen=True)
class Comparison:
    """Two cells of one task and condition."""

    a: str
    b: str
    task: str
    condition: str
    successes_a: int
    episodes_a: int
    successes_b: int
    episodes_b: int
    fisher_p: float
    paired_seeds: int  # seeds both rolled out
    only_a: int  # of those, solved by a and not by b
    only_b: int
    mcnemar_p: float | None  # None when no seed is shared


@dataclass(frozen=True)
class OneRate:
    """Three or more cells of one task and condition, tested together."""

    task: str
    condition: str
    labels: list[str]
    successes: list[int]
    episodes: list[int]
    p: float | None  # Freeman-Halton exact test; None when too large to enumerate


def episodes_file(path: Path) -> Path:
    file = path / "episodes.jsonl" if path.is_dir() else path
    if not file.is_file():
        raise FileNotFoundError(f"{path}: no episodes.jsonl there")
    return file


def load_outcomes(
    sources: tuple[str, ...], first: int | None = None
) -> dict[CellKey, dict[int, bool]]:
    """Seed -> success per cell, in first-seen order. A seed recorded twice in one source (a
    resumed run) counts once; one cell coming from two sources is an error (name them)."""
    if first is not None and first <= 0:
        raise ValueError(f"--first must be positive, got {first}")
    outcomes: dict[CellKey, dict[int, bool]] = {}
    for source in sources:
        label, named, path = source.partition("=")
        if not named:  # a bare path
            label, path = "", source
        records = read_records(episodes_file(Path(path)))
        if not records:
            raise ValueError(f"{path}: no complete episode records")
        cells: dict[CellKey, dict[int, bool]] = {}
        for record in records:
            key = (label or record.method, record.task, record.condition)
            cells.setdefault(key, {})[record.seed] = record.success
        methods = {record.method for record in records}
        if label and len(methods) > 1:
            raise ValueError(f"{source}: LABEL= names one method, the file holds {sorted(methods)}")
        for key, by_seed in cells.items():
            if key in outcomes:
                raise ValueError(f"cell {key} comes from two sources: name them, e.g. run1={path}")
            seeds = sorted(by_seed)[:first]
            outcomes[key] = {seed: by_seed[seed] for seed in seeds}
    return outcomes


def compare(outcomes: dict[CellKey, dict[int, bool]]) -> list[Comparison]:
    """Every pair of cells that share task and condition, in first-seen order."""
    comparisons = []
    for (key_a, a), (key_b, b) in itertools.combinations(outcomes.items(), 2):
        if key_a[1:] != key_b[1:]:
            continue
        shared = sorted(a.keys() & b.keys())
        only_a = sum(a[s] and not b[s] for s in shared)
        only_b = sum(b[s] and not a[s] for s in shared)
        comparisons.append(
            Comparison(
                a=key_a[0],
                b=key_b[0],
                task=key_a[1],
                condition=key_a[2],
                successes_a=sum(a.values()),
                episodes_a=len(a),
                successes_b=sum(b.values()),
                episodes_b=len(b),
                fisher_p=fisher_exact(sum(a.values()), len(a), sum(b.values()), len(b)),
                paired_seeds=len(shared),
                only_a=only_a,
                only_b=only_b,
                mcnemar_p=mcnemar_exact(only_a, only_b) if shared else None,
            )
        )
    return comparisons


def one_rate(outcomes: dict[CellKey, dict[int, bool]]) -> list[OneRate]:
    """Each task and condition with three or more cells, in first-seen order."""
    groups: dict[tuple[str, str], list[tuple[str, dict[int, bool]]]] = {}
    for (label, task, condition), by_seed in outcomes.items():
        groups.setdefault((task, condition), []).append((label, by_seed))
    tests = []
    for (task, condition), cells in groups.items():
        if len(cells) < 3:
            continue
        counts = [(sum(by_seed.values()), len(by_seed)) for _, by_seed in cells]
        try:
            p = one_rate_exact(counts)
        except ValueError:  # too many tables to enumerate
            p = None
        tests.append(
            OneRate(
                task=task,
                condition=condition,
                labels=[label for label, _ in cells],
                successes=[k for k, _ in counts],
                episodes=[n for _, n in counts],
                p=p,
            )
        )
    return tests


def _p(value: float | None) -> str:
    if value is None:
        return "-"
    return f"{value:.2g}" if value < 0.01 else f"{value:.3f}"


def format_tables(
    outcomes: dict[CellKey, dict[int, bool]],
    comparisons: list[Comparison],
    one_rates: Sequence[OneRate] = (),
) -> str:
    lines = [
        "| label | task | condition | successes | rate [95% Wilson] | seeds |",
        "|---|---|---|---|---|---|",
    ]
    for (label, task, condition), by_seed in outcomes.items():
        k, n = sum(by_seed.values()), len(by_seed)
        low, high = wilson_interval(k, n)
        seeds = f"{min(by_seed)}-{max(by_seed)}"
        condition_label = CONDITION_LABELS.get(condition, condition)
        lines.append(
            f"| {label} | {task} | {condition_label} | {k}/{n} | "
            f"{100 * k / n:.0f}% [{100 * low:.0f}, {100 * high:.0f}] | {seeds} |"
        )
    if comparisons:
        lines += [
            "",
            "| a | b | task | condition | a | b | Fisher p | shared seeds | a only | b only"
            " | McNemar p |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for c in comparisons:
            lines.append(
                f"| {c.a} | {c.b} | {c.task} | {CONDITION_LABELS.get(c.condition, c.condition)}"
                f" | {c.successes_a}/{c.episodes_a} | {c.successes_b}/{c.episodes_b}"
                f" | {_p(c.fisher_p)} | {c.paired_seeds} | {c.only_a} | {c.only_b}"
                f" | {_p(c.mcnemar_p)} |"
            )
    if one_rates:
        lines += [
            "",
            "| task | condition | cells | successes | one rate for all, exact p (Freeman-Halton) |",
            "|---|---|---|---|---|",
        ]
        for t in one_rates:
            counts = ", ".join(f"{k}/{n}" for k, n in zip(t.successes, t.episodes, strict=True))
            lines.append(
                f"| {t.task} | {CONDITION_LABELS.get(t.condition, t.condition)}"
                f" | {', '.join(t.labels)} | {counts} | {_p(t.p)} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    args = tyro.cli(CompareArgs, args=sys.argv[1:] if argv is None else argv)
    if not args.sources:
        raise ValueError("name at least one source: an episodes.jsonl or its folder")
    outcomes = load_outcomes(args.sources, args.first)
    comparisons, one_rates = compare(outcomes), one_rate(outcomes)
    print(format_tables(outcomes, comparisons, one_rates))
    if args.json is not None:
        cells = [
            {
                "label": label,
                "task": task,
                "condition": condition,
                "successes": sum(by_seed.values()),
                "episodes": len(by_seed),
                "solved_seeds": [seed for seed, success in by_seed.items() if success],
                "failed_seeds": [seed for seed, success in by_seed.items() if not success],
            }
            for (label, task, condition), by_seed in outcomes.items()
        ]
        comparisons_ = [asdict(c) for c in comparisons]
        one_rates_ = [asdict(t) for t in one_rates]
        write_result_json(
            args.json, {"cells": cells, "comparisons": comparisons_, "one_rate": one_rates_}
        )
