"""Per-episode records -> success cells -> the paper's tables and its block-camera figure.

`episodes.jsonl` holds one `EpisodeRecord` per line; a cell is (method, task, condition) with
k successes out of N, reported with its 95% Wilson interval.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from tacvla.evaluate.rollout import EpisodeRecord
from tacvla.evaluate.wilson import wilson_interval
from tacvla.task_facts import DISASSEMBLY_TASKS, TASK_FACTS

CONDITION_LABELS: dict[str, str] = {
    "nominal": "nominal",
    "block_camera": "front camera blocked",
    "human_disturbance": "human disturbance",
    "dim_light": "dim light",
}


@dataclass(frozen=True)
class Cell:
    """k successes out of N episodes for one (method, task, condition)."""

    method: str
    task: str
    condition: str
    successes: int
    episodes: int

    @property
    def rate(self) -> float:
        return self.successes / self.episodes

    def text(self) -> str:
        """`14/20 70% [48, 86]` (the interval in percent)."""
        low, high = wilson_interval(self.successes, self.episodes)
        return (
            f"{self.successes}/{self.episodes} {100 * self.rate:.0f}% "
            f"[{100 * low:.0f}, {100 * high:.0f}]"
        )


def append_record(path: Path, record: EpisodeRecord) -> None:
    """Add one episode to a JSONL file (one `write` per line, so a kill loses at most it)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("ab+") as f:
        torn = False
        if f.seek(0, 2) > 0:
            f.seek(-1, 2)
            torn = f.read(1) != b"\n"
        # A killed run can leave a torn last line; start on a fresh one so ours survives.
        f.write((("\n" if torn else "") + json.dumps(asdict(record)) + "\n").encode())


def read_records(path: Path) -> list[EpisodeRecord]:
    """Every complete record in `path`; a torn last line (a killed run) is ignored."""
    if not path.is_file():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(EpisodeRecord(**json.loads(line)))
        except (json.JSONDecodeError, TypeError):
            continue
    return records


def cells_from_records(records: Iterable[EpisodeRecord]) -> list[Cell]:
    """Success counts per (method, task, condition), in first-seen order; a seed recorded
    twice (a resumed run) counts once."""
    seen: dict[tuple[str, str, str], dict[int, bool]] = {}
    for record in records:
        seen.setdefault(record.cell, {})[record.seed] = record.success
    return [
        Cell(method, task, condition, sum(by_seed.values()), len(by_seed))
        for (method, task, condition), by_seed in seen.items()
    ]


def success_table(cells: Sequence[Cell], condition: str, methods: Sequence[str]) -> str:
    """Markdown table in Table I's layout for one condition: one row per method, one column
    per task present (in the paper's order, Table I: T1-T4, their average, then in-box
    picking), plus the disassembly average when a disassembly task is present."""
    by_key = {(c.method, c.task): c for c in cells if c.condition == condition}
    tasks = [t for t in TASK_FACTS if any(task == t for _, task in by_key)]
    disassembly = [t for t in tasks if t in DISASSEMBLY_TASKS]
    header = ["method", *(TASK_FACTS[t].label for t in tasks)]
    if disassembly:
        header.insert(1 + len(disassembly), "disassembly avg")
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for method in methods:
        if not any(m == method for m, _ in by_key):
            continue
        row = [method_label(method)]
        for task in tasks:
            cell = by_key.get((method, task))
            row.append(cell.text() if cell else "-")
            if disassembly and task == disassembly[-1]:
                row.append(_average(by_key, method, disassembly))
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def method_label(method: str) -> str:
    """The printed name of a registered method; other ids (e.g. `remote`) print as given."""
    from tacvla.methods import get_method

    try:
        return get_method(method).label
    except KeyError:
        return method


def _average(by_key: dict[tuple[str, str], Cell], method: str, tasks: Sequence[str]) -> str:
    present = [by_key[(method, t)] for t in tasks if (method, t) in by_key]
    if not present:
        return "-"
    return f"{100 * sum(c.rate for c in present) / len(present):.1f}%"


def plot_condition_bars(
    cells: Sequence[Cell],
    path: Path,
    methods: Sequence[str],
    conditions: Sequence[str] = ("nominal", "block_camera"),
    tasks: Sequence[str] = DISASSEMBLY_TASKS,
) -> Path | None:
    """The paper's block-camera figure: grouped bars per task, one colour per method, solid
    for the first condition and hatched for the second, with Wilson error bars. Returns None
    when no cell matches."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_key = {(c.method, c.task, c.condition): c for c in cells}
    tasks = [t for t in tasks if any(c.task == t and c.condition in conditions for c in cells)]
    methods = [m for m in methods if any(c.method == m for c in cells)]
    if not tasks or not methods:
        return None
    bars = [(m, cond) for m in methods for cond in conditions]
    width = 0.8 / len(bars)
    colours = plt.get_cmap("tab10")
    fig, ax = plt.subplots(figsize=(max(6.0, 1.8 * len(tasks)), 3.2 + 0.18 * len(bars)))
    for i, (method, condition) in enumerate(bars):
        xs: list[float] = []
        heights: list[float] = []
        errors: list[list[float]] = [[], []]
        for j, task in enumerate(tasks):
            cell = by_key.get((method, task, condition))
            if cell is None:
                continue
            low, high = wilson_interval(cell.successes, cell.episodes)
            xs.append(j - 0.4 + (i + 0.5) * width)
            heights.append(100 * cell.rate)
            # max(0, .): at 0/N and N/N the bound equals the rate up to float rounding.
            errors[0].append(100 * max(0.0, cell.rate - low))
            errors[1].append(100 * max(0.0, high - cell.rate))
        ax.bar(
            xs,
            heights,
            width,
            yerr=errors,
            capsize=2,
            color=colours(methods.index(method)),
            hatch="//" if conditions.index(condition) else None,
            edgecolor="white" if conditions.index(condition) else None,
            label=f"{method_label(method)}, {CONDITION_LABELS.get(condition, condition)}",
        )
    ax.set_xticks(range(len(tasks)), [TASK_FACTS[t].label if t in TASK_FACTS else t for t in tasks])
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=7, ncols=2, loc="upper center", bbox_to_anchor=(0.5, -0.12))
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path
