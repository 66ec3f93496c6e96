"""Where each model's own episodes first hold the object, and what follows from there.

    python benchmarks/first_hold.py run --profiles full_seed2 full_seed3 full_seed4
    python benchmarks/first_hold.py report --profiles full_seed2 full_seed3 full_seed4 \\
        --results-dir results/diagnosis/first_hold

`run` rolls each profile's trained models (`--methods`, default the TacVLA family) out
again on the benchmark's evaluation seeds and cells (`--tasks`, `--conditions`; default T1-T4,
nominal and with the front camera blocked, where the profile runs that cell), under the
profile's execution, the policy acting from the start, and traces every episode
(`grasp_trace.py --summary`: `tacvla.evaluate.grasp.GraspTrace`). It also traces the scripted
expert on the same seeds, once per task, as the reference grasp. Each cell is written to
`--out`/PROFILE as it finishes, and a cell already there is skipped.

`report` checks that every traced episode ended as the benchmark's own
(`--results-root`/PROFILE/episodes.jsonl), then splits each model's episodes by its first
hold (both pads on the object): how far the hand then is from where the expert's hand is
when it first holds on the same seed (horizontal distance to the object's centre, and the
height above it relative to the expert's), within `--near-mm` or beyond. It reports this
per profile and over all of them, and compares the methods' success after a near and after
a far first hold (Fisher's exact test, pooled over profiles and tasks).

It asks whether a method's lead comes from reaching a better first hold (the approach) or
from doing better after an equally good or bad one (after the first touch, where the pad
reads the object). It also splits the first holds by what else the expert's have: the hand
at rest (it moved at most `--rest-mm` on that step; the expert's move 0.2-0.4 mm) and square
to the object (the hand's yaw less the object's within `--square-deg`; the expert's: 0),
and gives how many steps later than the expert's each first hold came and how far the grip
then slid up the object while it was still on its mount.

Almost every failure touches the object first (`first_contact_step` in the benchmark's
episodes), so `handover.py`'s "approach" failures include this first touch.

Diagnosis of reported results: nothing is chosen from it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import statistics
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Literal

import tyro

from tacvla.benchmark.profiles import PROFILES
from tacvla.evaluate.report import CONDITION_LABELS, method_label, read_records
from tacvla.evaluate.significance import fisher_exact
from tacvla.provenance import write_result_json
from tacvla.task_facts import TASK_FACTS

sys.path.insert(0, str(Path(__file__).resolve().parent))
from handover import (
    EXPERT,
    FAMILY,
    cell_file,
    expert_rows,
    policy_path,
    run_cell,
    save_report,
)

DISASSEMBLY = ("tight_shaft", "press_clip", "shaft_rotation", "slide_pull")


@dataclasses.dataclass(frozen=True)
class Args:
    command: tyro.conf.Positional[Literal["run", "report"]]
    profiles: tuple[str, ...] = ("full",)
    out: str = "cache/first_hold"
    """A folder per profile: one JSON file per (method, task, condition) cell, and one per
    task for the expert."""
    methods: tuple[str, ...] = FAMILY
    tasks: tuple[str, ...] = DISASSEMBLY
    conditions: tuple[str, ...] = ("nominal", "block_camera")
    cache_dir: str = "cache/benchmark"
    results_root: str = "results"
    """report: where the benchmark wrote each profile's report (`PROFILE/episodes.jsonl`: each
    model's own episodes)."""
    near_mm: float = 5.0
    """report: a first hold within this distance (mm) of the expert's is near."""
    rest_mm: float = 1.0
    """report: a first hold on whose step the hand moved at most this (mm) is at rest."""
    square_deg: float = 5.0
    """report: a first hold whose hand's yaw is within this of the object's is square."""
    results_dir: str = ""
    """report: also write results.md and summary.json here."""


def run(args: Args) -> None:
    for name in args.profiles:
        run_profile(args, name)


def run_profile(args: Args, name: str) -> None:
    profile, out = PROFILES[name], Path(args.out) / name
    for task in args.tasks:
        path = cell_file(out, EXPERT, task, "nominal")
        if not path.exists():
            write_result_json(path, {"profile": name, "episodes": expert_rows(profile, task)})
        for method in args.methods:
            policy = policy_path(profile, Path(args.cache_dir), method, task)
            if not policy.exists():
                raise FileNotFoundError(f"no trained model at {policy}: run the benchmark first")
            for condition in args.conditions:
                path = cell_file(out, method, task, condition)
                if path.exists() or (task, condition) not in profile.cells():
                    continue
                rows = run_cell(profile, policy, task, condition, expert_until=None)
                write_result_json(path, {"profile": name, "policy": str(policy),
                                         "episodes": rows})  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Hold:
    """One episode of a model: where it first held, against the expert on the same seed."""

    profile: str
    method: str
    task: str
    condition: str
    seed: int
    success: bool
    offset_mm: float  # distance from the expert's first hold (nan: it never held)
    speed_mm: float = math.nan  # how far the hand moved on the step of the first hold
    yaw_deg: float = math.nan  # the hand's yaw less the object's then
    delay: float = math.nan  # the first hold's step less the expert's on the same seed
    slid_mm: float = math.nan  # how far the grip then slid up the object on its mount

    @property
    def held(self) -> bool:
        return not math.isnan(self.offset_mm)


def first_hold_offset(row: dict, expert: dict) -> float:
    """mm between a first hold and the expert's on the same seed: the horizontal distances to
    the object's centre and the heights above it, differenced; nan if either never held."""
    if not row["held"] or not expert["held"]:
        return math.nan
    dxy = row["grasp_xy"] - expert["grasp_xy"]
    dz = row["grasp_dz"] - expert["grasp_dz"]
    return 1000 * math.hypot(dxy, dz)


def _rows(path: Path) -> dict[int, dict]:
    if not path.exists():
        raise FileNotFoundError(f"no traced episodes at {path}: run `first_hold.py run` first")
    return {row["seed"]: row for row in json.loads(path.read_text())["episodes"]}


def read_holds(
    profile: str, out: Path, episodes: Path, methods: Iterable[str], tasks: Iterable[str],
    conditions: Iterable[str],
) -> list[Hold]:  # fmt: skip
    """Every traced episode as a `Hold`. A traced episode whose outcome differs from the
    benchmark's own, or a seed missing on either side, is an error: the trace must be the
    benchmark's episode, run again."""
    own = {(r.method, r.task, r.condition, r.seed): r.success for r in read_records(episodes)}
    ran = {(task, condition) for _, task, condition, _ in own}
    holds = []
    for task in tasks:
        expert = _rows(cell_file(out, EXPERT, task, "nominal"))
        for method in methods:
            for condition in conditions:
                if (task, condition) not in ran:
                    continue
                rows = _rows(cell_file(out, method, task, condition))
                for seed, row in rows.items():
                    key = (method, task, condition, seed)
                    if own.get(key) != row["success"]:
                        raise ValueError(
                            f"{key}: traced success {row['success']}, the benchmark's "
                            f"{own.get(key, 'missing')}"
                        )
                    offset = first_hold_offset(row, expert[seed])
                    holds.append(
                        Hold(profile, method, task, condition, seed, row["success"], offset,
                             **_hand_at_hold(row, expert[seed]))
                    )  # fmt: skip
    return holds


def _hand_at_hold(row: dict, expert: dict) -> dict[str, float]:
    """The hand at a first hold: its speed (mm per step), its yaw to the object (degrees), its
    delay after the expert's first hold (steps), and how far the grip then slid up the
    object on its mount (mm); nan where either never held."""
    if not row["held"] or not expert["held"]:
        return {}
    return {
        "speed_mm": 1000 * row["grasp_speed"],
        "yaw_deg": math.degrees(row["grasp_yaw"]),
        "delay": float(row["grasp_step"] - expert["grasp_step"]),
        "slid_mm": 1000 * row["slid_up"],
    }


def _near(holds: Sequence[Hold], near_mm: float) -> list[Hold]:
    return [h for h in holds if h.held and h.offset_mm <= near_mm]


def _far(holds: Sequence[Hold], near_mm: float) -> list[Hold]:
    return [h for h in holds if h.held and h.offset_mm > near_mm]


def _split(holds: Sequence[Hold], near_mm: float) -> str:
    near, far = _near(holds, near_mm), _far(holds, near_mm)
    never = [h for h in holds if not h.held]
    offsets = [h.offset_mm for h in holds if h.held]
    median = statistics.median(offsets) if offsets else math.nan

    def solved(group: list[Hold]) -> str:
        return f"{sum(h.success for h in group)}/{len(group)}"

    return (
        f"{sum(h.success for h in holds)}/{len(holds)} | {median:.1f} | {solved(near)} "
        f"| {solved(far)} | {solved(never)}"
    )


def _median(values: Iterable[float]) -> str:
    values = [v for v in values if not math.isnan(v)]
    return f"{statistics.median(values):.1f}" if values else "-"


def _hand_row(holds: Sequence[Hold], rest_mm: float, square_deg: float) -> str:
    """A method's first holds split at rest / moving and square / turned, with medians."""
    held = [h for h in holds if h.held]
    rest = [h for h in held if h.speed_mm <= rest_mm]
    moving = [h for h in held if h.speed_mm > rest_mm]
    square = [h for h in held if abs(h.yaw_deg) <= square_deg]
    turned = [h for h in held if abs(h.yaw_deg) > square_deg]
    return (
        f"{len(held)} | {_median(h.speed_mm for h in held)} | {_fisher(rest, moving)} | "
        f"{_median(abs(h.yaw_deg) for h in held)} | {_fisher(square, turned)} | "
        f"{_median(h.delay for h in held)} | {_median(h.slid_mm for h in held)}"
    )


def report(holds: list[Hold], near_mm: float, rest_mm: float = 1.0, square_deg: float = 5.0) -> str:
    profiles = list(dict.fromkeys(h.profile for h in holds))
    methods = list(dict.fromkeys(h.method for h in holds))
    conditions = list(dict.fromkeys(h.condition for h in holds))
    tasks = list(dict.fromkeys(h.task for h in holds))
    head = (
        "| method | solved | median first-hold offset, mm | solved after a near first hold "
        "| after a far one | never held |"
    )
    lines = [
        f"# Where the first hold is: {', '.join(f'`{p}`' for p in profiles)}",
        "",
        "Each model's own episodes (the benchmark's, run again: every outcome matches), split "
        "by the first hold's distance from the expert's on the same seed: near is within "
        f"{near_mm:g} mm.",
    ]
    for condition in conditions:
        here = [h for h in holds if h.condition == condition]
        label = CONDITION_LABELS.get(condition, condition)
        task_labels = ", ".join(TASK_FACTS[t].label for t in tasks)
        lines += ["", f"## {label}, {task_labels}, all profiles", "", head, "|---" * 6 + "|"]
        for m in methods:
            lines.append(f"| {method_label(m)} | {_split(_of(here, method=m), near_mm)} |")
        lines += ["", "Method against method, all profiles: solved after a near first hold, "
                  "and after a far one (Fisher's exact p):", "",
                  "| pair | near | far |", "|---|---|---|"]  # fmt: skip
        for i, a in enumerate(methods):
            for b in methods[i + 1 :]:
                cells = [
                    _fisher(
                        group(_of(here, method=a), near_mm), group(_of(here, method=b), near_mm)
                    )
                    for group in (_near, _far)
                ]
                lines.append(
                    f"| {method_label(a)} vs {method_label(b)} | " + " | ".join(cells) + " |"
                )
        hand_head = (
            "| method | first holds | median hand speed, mm/step | solved at rest vs moving "
            "| median abs yaw to the object, deg | solved square vs turned "
            "| median delay after the expert's, steps | median slide up the object held, mm |"
        )
        lines += [
            "", f"The hand at the first hold, all profiles: at rest is at most {rest_mm:g} mm "
            f"moved on that step, square within {square_deg:g} degrees of the object's yaw "
            "(Fisher's exact p between the two groups):", "", hand_head, "|---" * 8 + "|",
        ]  # fmt: skip
        for m in methods:
            lines.append(
                f"| {method_label(m)} | {_hand_row(_of(here, method=m), rest_mm, square_deg)} |"
            )
        lines += ["", f"The same, near first holds only (within {near_mm:g} mm):", "",
                  hand_head, "|---" * 8 + "|"]  # fmt: skip
        for m in methods:
            near = _near(_of(here, method=m), near_mm)
            lines.append(f"| {method_label(m)} | {_hand_row(near, rest_mm, square_deg)} |")
        lines += ["", "Per profile:", "", "| profile " + head, "|---" * 7 + "|"]
        for p in profiles:
            for m in methods:
                lines.append(f"| `{p}` | {method_label(m)} | "
                             f"{_split(_of(here, profile=p, method=m), near_mm)} |")  # fmt: skip
        lines += ["", "Per task, all profiles:", "", "| task " + head, "|---" * 7 + "|"]
        for t in tasks:
            for m in methods:
                lines.append(f"| {TASK_FACTS[t].label} | {method_label(m)} | "
                             f"{_split(_of(here, task=t, method=m), near_mm)} |")  # fmt: skip
        lines += ["", "The hand at the first hold per task, all profiles:", "",
                  "| task " + hand_head, "|---" * 9 + "|"]  # fmt: skip
        for t in tasks:
            for m in methods:
                row = _hand_row(_of(here, task=t, method=m), rest_mm, square_deg)
                lines.append(f"| {TASK_FACTS[t].label} | {method_label(m)} | {row} |")
    return "\n".join(lines) + "\n"


def _of(holds: Sequence[Hold], **fields: str) -> list[Hold]:
    return [h for h in holds if all(getattr(h, k) == v for k, v in fields.items())]


def _fisher(a: Sequence[Hold], b: Sequence[Hold]) -> str:
    solved_a, solved_b = sum(h.success for h in a), sum(h.success for h in b)
    if not a or not b:
        return f"{solved_a}/{len(a)} vs {solved_b}/{len(b)}"
    p = fisher_exact(solved_a, len(a), solved_b, len(b))
    return f"{solved_a}/{len(a)} vs {solved_b}/{len(b)}, p = {p:.2g}"


def main(args: Args) -> None:
    if args.command == "run":
        run(args)
        return
    holds = [
        hold
        for name in args.profiles
        for hold in read_holds(
            name, Path(args.out) / name, Path(args.results_root) / name / "episodes.jsonl",
            args.methods, args.tasks, args.conditions,
        )
    ]  # fmt: skip
    text = report(holds, args.near_mm, args.rest_mm, args.square_deg)
    print(text)
    if args.results_dir:
        episodes = [dataclasses.asdict(h) for h in holds]
        save_report(args.results_dir, text, {"profiles": args.profiles, "episodes": episodes})


if __name__ == "__main__":
    main(tyro.cli(Args))
