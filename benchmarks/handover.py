"""Before or after the grasp: where a benchmark profile's failures happen.

    python benchmarks/handover.py run --profile full_seed2 --out cache/handover/full_seed2
    python benchmarks/handover.py report --profile full_seed2 --out cache/handover/full_seed2 \\
        --episodes results/full_seed2/episodes.jsonl \\
        --results-dir results/diagnosis/handover_full_seed2

`run` rolls each of the profile's trained models (`--methods`, default the TacVLA family) out
again on the benchmark's evaluation seeds and cells (`--tasks`, `--conditions`; default every
task, nominal and with the front camera blocked, where the profile runs that cell: in-box
only nominal). This time the scripted expert drives each episode until its hand is open at
the grasp pose, and the policy does the rest under the profile's execution
(`grasp_trace.py --expert-until grasp`). Each cell is written to `--out` as it finishes,
and a cell already there is skipped.

With `--grasp-offset-mm D` the expert aims its grasp D mm off the object's centre (a
direction drawn per seed), and `run` also traces the expert's own episodes from the same
grasps, as the control: how each model copes with a grasp placed wrong by that much.

`report` puts each cell beside the same model's own episodes from the benchmark
(`--episodes`, its `episodes.jsonl`): "own" is the benchmark's count, and "from the grasp
pose" is this one's.
- A failure that the handover turns into a success lay before the grasp: in the approach,
  or in the first touch and the grasp's placement (almost every failing episode touches
  the object first; `first_hold.py` tells the two apart).
- A failure that remains lies in the contact phase after a well-placed grasp.
Between methods, an exact McNemar test over the handover episodes (paired by task,
condition and seed) compares them once the approach is the same. It takes the trained models
as fixed, as the benchmark's own pooled tests do.

Diagnosis of reported results: nothing is chosen from it.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Literal

import numpy as np
import tyro
from tqdm import tqdm

from tacvla.benchmark.profiles import PROFILES, Profile
from tacvla.evaluate import eval_seeds
from tacvla.evaluate.grasp import GraspTrace, trace_grasp
from tacvla.evaluate.report import CONDITION_LABELS, method_label, read_records
from tacvla.evaluate.significance import mcnemar_exact
from tacvla.methods import load_exported
from tacvla.provenance import write_result_json
from tacvla.sim import TASKS, make_env
from tacvla.task_facts import TASK_FACTS
from tacvla.train.loop import POLICY_DIR

sys.path.insert(0, str(Path(__file__).resolve().parent))
import grasp_trace  # the sibling script whose handover this runs

FAMILY = ("tacvla", "no_gating", "no_tactile")
EXPERT = "expert"  # the scripted expert's own episodes, in a cell file of their own
# The expert's phase at which it hands over: the open hand at the grasp pose.
PHASE: grasp_trace.ExpertPhase = "grasp"


@dataclasses.dataclass(frozen=True)
class Args:
    command: tyro.conf.Positional[Literal["run", "report"]]
    profile: str = "full"
    out: str = "cache/handover/full"
    """One JSON file per (method, task, condition) cell."""
    methods: tuple[str, ...] = FAMILY
    tasks: tuple[str, ...] = tuple(TASK_FACTS)
    conditions: tuple[str, ...] = ("nominal", "block_camera")
    cache_dir: str = "cache/benchmark"
    episodes: str = ""
    """report: the benchmark's episodes.jsonl for the same profile (each model's own run)."""
    results_dir: str = ""
    """report: also write results.md and summary.json here."""
    grasp_offset_mm: float = 0.0
    """The expert aims its grasp this far (mm) off the object's centre, horizontally, in a
    direction drawn per seed (`grasp_trace.py --grasp-offset-mm`): how each model does from a
    grasp placed wrong by that much. `report` checks the cells ran with it."""


def policy_path(profile: Profile, cache_dir: Path, method: str, task: str) -> Path:
    """Where the benchmark exported `method`'s model for `task` (per-task protocol)."""
    unit = "all" if profile.protocol == "multi_task" else task
    return cache_dir / profile.cache_name / profile.train_stage / method / unit / POLICY_DIR


def cell_file(out: Path, method: str, task: str, condition: str) -> Path:
    return out / f"{method}__{task}__{condition}.json"


def trace_args(
    profile: Profile,
    policy: Path,
    task: str,
    condition: str,
    expert_until: grasp_trace.ExpertPhase | None = PHASE,
    grasp_offset_mm: float = 0.0,
) -> grasp_trace.Args:
    """`grasp_trace.py`'s settings for one cell: the profile's images and execution, handed
    over at the grasp pose (or at `expert_until`; None: the policy acts from the start),
    `grasp_offset_mm` off the object's centre."""
    execution = profile.execution
    return grasp_trace.Args(
        policy=str(policy),
        task=task,
        condition=condition,
        image_size=profile.image_size,
        execute_steps=execution.execute_steps,
        free_steps=execution.free_steps,
        ensemble=execution.ensemble,
        ensemble_statistic=execution.statistic,
        expert_until=expert_until,
        grasp_offset_mm=grasp_offset_mm,
    )


def episode_row(seed: int, grasp: GraspTrace) -> dict:
    """One episode's JSON row: its seed and its `GraspTrace`, as plain numbers."""
    fields = {k: v.item() if isinstance(v, np.generic) else v for k, v in vars(grasp).items()}
    return {"seed": seed, **fields}


def run_cell(
    profile: Profile,
    policy: Path,
    task: str,
    condition: str,
    expert_until: grasp_trace.ExpertPhase | None = PHASE,
    grasp_offset_mm: float = 0.0,
) -> list[dict]:
    """Every evaluation seed of one cell, handed over at the grasp pose (`expert_until` and
    `grasp_offset_mm` as in `trace_args`): one row each."""
    args = trace_args(profile, policy, task, condition, expert_until, grasp_offset_mm)
    method, model = load_exported(policy)
    wrapped = method.wrap(model)
    steps = args.execute_steps or method.execute_steps(model.config)
    rows = []
    for seed in tqdm(eval_seeds(profile.episodes), desc=f"{policy.parts[-3]} {task} {condition}"):
        env = grasp_trace._make(args, method)
        act = grasp_trace._policy(args, wrapped, steps, TASKS[task].prompt, env, seed)
        grasp = trace_grasp(env, act, seed)
        env.close()
        rows.append(episode_row(seed, grasp))
    return rows


def expert_rows(profile: Profile, task: str, grasp_offset_mm: float = 0.0) -> list[dict]:
    """The scripted expert's own episode on every evaluation seed of `task`, its grasp aimed
    `grasp_offset_mm` off the object's centre as in `trace_args`: one row each."""
    rows = []
    for seed in tqdm(eval_seeds(profile.episodes), desc=f"expert {task}"):
        env = make_env(task, image_size=profile.image_size)
        offset = grasp_trace.grasp_offset(seed, grasp_offset_mm) if grasp_offset_mm else None
        expert = grasp_trace._expert(env, seed, offset)
        rows.append(episode_row(seed, trace_grasp(env, expert.act, seed)))
        env.close()
    return rows


def run(args: Args) -> None:
    profile, out = PROFILES[args.profile], Path(args.out)
    if args.grasp_offset_mm:  # the control: the expert itself, from the same offset grasps
        for task in args.tasks:
            path = cell_file(out, EXPERT, task, "nominal")
            if not path.exists():
                rows = expert_rows(profile, task, args.grasp_offset_mm)
                write_result_json(path, {"profile": args.profile, "episodes": rows,
                                         "grasp_offset_mm": args.grasp_offset_mm})  # fmt: skip
    for method in args.methods:
        for task in args.tasks:
            policy = policy_path(profile, Path(args.cache_dir), method, task)
            if not policy.exists():
                raise FileNotFoundError(
                    f"no trained model at {policy}: run `tacvla benchmark --profile "
                    f"{args.profile} --methods {method} --tasks {task}` first"
                )
            for condition in args.conditions:
                path = cell_file(out, method, task, condition)
                if path.exists() or (task, condition) not in profile.cells():
                    continue
                rows = run_cell(profile, policy, task, condition,
                                grasp_offset_mm=args.grasp_offset_mm)  # fmt: skip
                write_result_json(path, {"profile": args.profile, "policy": str(policy),
                                         "phase": PHASE, "grasp_offset_mm": args.grasp_offset_mm,
                                         "episodes": rows})  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Cell:
    """One (method, task, condition): the seeds solved from the model's own approach and
    from the grasp pose."""

    method: str
    task: str
    condition: str
    own: frozenset[int]
    handed: frozenset[int]
    seeds: frozenset[int]


def read_cells(
    out: Path, episodes: Path, methods: Iterable[str], tasks: Iterable[str],
    conditions: Iterable[str], grasp_offset_mm: float = 0.0,
) -> list[Cell]:  # fmt: skip
    """Join the handover cells in `out` with the benchmark's own episodes. A (task,
    condition) the benchmark never ran (in-box with the front camera blocked) is left out;
    a cell missing from either side, whose seeds differ, or that ran with another grasp
    offset, is an error."""
    own: dict[tuple[str, str, str], dict[int, bool]] = {}
    for r in read_records(episodes):
        own.setdefault((r.method, r.task, r.condition), {})[r.seed] = r.success
    ran = {(task, condition) for _, task, condition in own}
    cells = []
    for method in methods:
        for task in tasks:
            for condition in conditions:
                key = (method, task, condition)
                if (task, condition) not in ran:
                    continue
                path = cell_file(out, *key)
                if not path.exists() or key not in own:
                    where = path if not path.exists() else episodes
                    raise FileNotFoundError(f"no {method} {task} {condition} episodes in {where}")
                cell = json.loads(path.read_text())
                if cell.get("grasp_offset_mm", 0.0) != grasp_offset_mm:
                    raise ValueError(
                        f"{path} ran with a {cell.get('grasp_offset_mm', 0.0)} mm grasp offset, "
                        f"not {grasp_offset_mm}"
                    )
                handed = {row["seed"]: row["success"] for row in cell["episodes"]}
                if set(handed) != set(own[key]):
                    raise ValueError(f"{path} and {episodes} ran different seeds for {key}")
                cells.append(Cell(
                    method, task, condition,
                    own=frozenset(s for s, ok in own[key].items() if ok),
                    handed=frozenset(s for s, ok in handed.items() if ok),
                    seeds=frozenset(handed),
                ))  # fmt: skip
    return cells


def paired(cells: list[Cell], a: str, b: str) -> tuple[int, int, float]:
    """Handover episodes A solves and B does not, the reverse, and the exact McNemar p,
    paired by (task, condition, seed)."""
    solved = {
        m: {(c.task, c.condition, s) for c in cells if c.method == m for s in c.handed}
        for m in (a, b)
    }
    only_a, only_b = len(solved[a] - solved[b]), len(solved[b] - solved[a])
    return only_a, only_b, mcnemar_exact(only_a, only_b)


def report(
    cells: list[Cell],
    profile: str,
    grasp_offset_mm: float = 0.0,
    expert: dict[str, tuple[int, int]] | None = None,
) -> str:
    """The tables of `read_cells`'s cells; `expert` (task -> solved, episodes) adds the
    scripted expert's own count from the same offset grasps (`read_expert`)."""
    methods = list(dict.fromkeys(c.method for c in cells))
    columns = list(dict.fromkeys((c.task, c.condition) for c in cells))
    conditions = list(dict.fromkeys(c.condition for c in cells))
    groups = [
        (CONDITION_LABELS.get(k, k), [c for c in cells if c.condition == k]) for k in conditions
    ]
    groups += [("all", cells)] if len(conditions) > 1 else []
    by_key = {(c.method, c.task, c.condition): c for c in cells}
    head = [f"{TASK_FACTS[t].label}, {CONDITION_LABELS.get(k, k)}" for t, k in columns]
    lines = [
        f"# Before or after the grasp: `{profile}`",
        "",
        "Each cell: the benchmark's own count -> the count from the expert's grasp pose "
        f"(`--expert-until {PHASE}`"
        + (f", aimed {grasp_offset_mm:g} mm off the object's centre" if grasp_offset_mm else "")
        + f"), of {len(cells[0].seeds)} evaluation seeds.",
        "",
        "| method | " + " | ".join(head) + " | total | approach failures fixed | still failing |",
        "|---|" + "---|" * (len(columns) + 3),
    ]
    for m in methods:
        row = [by_key[(m, t, k)] for t, k in columns]
        own, handed = sum(len(c.own) for c in row), sum(len(c.handed) for c in row)
        n = sum(len(c.seeds) for c in row)
        fixed = sum(len(c.handed - c.own) for c in row)
        lost = sum(len(c.own - c.handed) for c in row)
        counts = " | ".join(f"{len(c.own)} -> {len(c.handed)}" for c in row)
        lines.append(
            f"| {method_label(m)} | {counts} | {own} -> {handed} of {n} | {fixed} "
            f"| {n - handed} (own successes lost: {lost}) |"
        )
    if expert:
        counts = ", ".join(f"{TASK_FACTS[t].label} {k}/{n}" for t, (k, n) in expert.items())
        lines += ["", f"The scripted expert itself, from the same grasps: {counts}."]
    lines += ["", "By condition, own -> from the grasp pose:", "",
              "| method | " + " | ".join(name for name, _ in groups) + " |",
              "|---|" + "---|" * len(groups)]  # fmt: skip
    for m in methods:
        totals = []
        for _, group in groups:
            mine = [c for c in group if c.method == m]
            own, handed = sum(len(c.own) for c in mine), sum(len(c.handed) for c in mine)
            totals.append(f"{own} -> {handed} of {sum(len(c.seeds) for c in mine)}")
        lines.append(f"| {method_label(m)} | " + " | ".join(totals) + " |")
    lines += ["", "From the grasp pose, method against method: episodes only the first solves : "
              "only the second, exact McNemar p (paired by task, condition and seed):", "",
              "| pair | " + " | ".join(name for name, _ in groups) + " |",
              "|---|" + "---|" * len(groups)]  # fmt: skip
    for i, a in enumerate(methods):
        for b in methods[i + 1 :]:
            tests = [paired(group, a, b) for _, group in groups]
            pair = f"{method_label(a)} vs {method_label(b)}"
            lines.append(
                f"| {pair} | " + " | ".join(f"{x} : {y}, p = {p:.2g}" for x, y, p in tests) + " |"
            )
    return "\n".join(lines) + "\n"


def read_expert(out: Path, tasks: Iterable[str]) -> dict[str, tuple[int, int]]:
    """task -> (solved, episodes) of the expert's own episodes in `out`, for the tasks `run`
    traced it on (only with a grasp offset)."""
    counts = {}
    for task in tasks:
        path = cell_file(out, EXPERT, task, "nominal")
        if path.exists():
            rows = json.loads(path.read_text())["episodes"]
            counts[task] = (sum(bool(r["success"]) for r in rows), len(rows))
    return counts


def _jsonable(cell: Cell) -> dict:
    sets = {f: sorted(getattr(cell, f)) for f in ("own", "handed", "seeds")}
    return {**dataclasses.asdict(cell), **sets}


def main(args: Args) -> None:
    if args.command == "run":
        run(args)
        return
    if not args.episodes:
        raise SystemExit("report needs --episodes: the benchmark's episodes.jsonl for the profile")
    out, episodes = Path(args.out), Path(args.episodes)
    cells = read_cells(
        out, episodes, args.methods, args.tasks, args.conditions, args.grasp_offset_mm
    )
    expert = read_expert(out, args.tasks) if args.grasp_offset_mm else {}
    text = report(cells, args.profile, args.grasp_offset_mm, expert)
    print(text)
    if args.results_dir:
        summary = {"profile": args.profile, "grasp_offset_mm": args.grasp_offset_mm,
                   "cells": [_jsonable(c) for c in cells], "expert": expert}  # fmt: skip
        save_report(args.results_dir, text, summary)


def save_report(results_dir: str, text: str, summary: dict) -> None:
    """A diagnosis script's report: `results.md` (the text), and `summary.json` (its numbers,
    with the command that wrote them)."""
    results = Path(results_dir)
    results.mkdir(parents=True, exist_ok=True)
    (results / "results.md").write_text(text)
    command = "python " + " ".join(sys.argv)
    write_result_json(results / "summary.json", {"command": command, **summary})


if __name__ == "__main__":
    main(tyro.cli(Args))
