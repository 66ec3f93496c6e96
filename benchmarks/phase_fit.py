"""The open-loop fit by phase: do the models predict the approach equally well?

    python benchmarks/phase_fit.py run --profiles full_seed2 full_seed3 full_seed4 \\
        --out cache/phase_fit
    python benchmarks/phase_fit.py report --profiles full_seed2 full_seed3 full_seed4 \\
        --out cache/phase_fit --results-dir results/diagnosis/phase_fit

`run` scores each profile's trained models (`--methods`, default the TacVLA family; every
task of `--tasks`) on every frame of the task's held-out validation demonstrations, the
data of the benchmark's own held-out fit (validation seeds: no evaluation seed is used).
The score is the benchmark's open-loop fit (`tacvla.evaluate.open_loop`: relative MSE of
the executed actions, 0 exact, 1 no better than the mean action), split by phase:
- approach: the frames before the episode's first contact, by the contact rule the dataset
  records. There TacVLA's gate is closed and every method reads the same inputs.
- contact: the frames from the first contact on (holding, pulling, placing, releasing).
Every method is scored on the same frames, so the scores compare directly. Each (profile,
method, task) is written to `--out` as it finishes, and one already there is skipped.

`report` prints the scores per task and profile, and, for each pair of methods, on how many
(profile, task) models the first fits each phase better, with a two-sided exact sign test (the
binomial test McNemar's is).

It asks whether a closed-loop difference in the approach (`handover.py`) shows up already
in how the models fit the demonstrations' approach, or only once their own actions steer.
Diagnosis of reported results: nothing is chosen from it.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

from tacvla import keys
from tacvla.benchmark.profiles import PROFILES
from tacvla.data.collect import recorded_contact_rule
from tacvla.data.lerobot_v3 import LeRobotV3Dataset
from tacvla.evaluate.open_loop import method_open_loop_fit
from tacvla.evaluate.report import method_label
from tacvla.evaluate.significance import mcnemar_exact
from tacvla.methods import load_exported
from tacvla.provenance import write_result_json
from tacvla.task_facts import TASK_FACTS

sys.path.insert(0, str(Path(__file__).resolve().parent))
from handover import FAMILY, policy_path, save_report  # the sibling diagnosis script

PHASES = ("approach", "contact")


@dataclasses.dataclass(frozen=True)
class Args:
    command: tyro.conf.Positional[Literal["run", "report"]]
    profiles: tuple[str, ...] = ("full",)
    out: str = "cache/phase_fit"
    """One JSON file per (profile, method, task)."""
    methods: tuple[str, ...] = FAMILY
    tasks: tuple[str, ...] = tuple(TASK_FACTS)
    cache_dir: str = "cache/benchmark"
    results_dir: str = ""
    """report: also write results.md and summary.json here."""


def phase_rows(dataset: LeRobotV3Dataset) -> dict[str, list[int]]:
    """The dataset's frames by phase: before each episode's first contact (by the contact
    rule the dataset records) and from it on. An episode that never touches is all approach."""
    rule = recorded_contact_rule(dataset.info)
    if rule is None:
        raise ValueError(f"{dataset.root} records no contact rule: the phases are unknown")
    contact = rule.contact(dataset.frames()[keys.TACTILE])
    rows: dict[str, list[int]] = {phase: [] for phase in PHASES}
    for episode in range(dataset.num_episodes):
        start, stop = dataset.episode_range(episode)
        touched = np.flatnonzero(contact[start:stop])
        first = start + int(touched[0]) if touched.size else stop
        rows["approach"] += range(start, first)
        rows["contact"] += range(first, stop)
    return rows


def unit_file(out: Path, profile: str, method: str, task: str) -> Path:
    return out / f"{profile}__{method}__{task}.json"


def run(args: Args) -> None:
    out, cache_dir = Path(args.out), Path(args.cache_dir)
    for name in args.profiles:
        profile = PROFILES[name]
        for task in args.tasks:
            held_out = cache_dir / profile.cache_name / "validation" / task
            by_phase = phase_rows(LeRobotV3Dataset(held_out))
            for method in args.methods:
                path = unit_file(out, name, method, task)
                policy = policy_path(profile, cache_dir, method, task)
                if path.exists():
                    continue
                if not policy.exists():
                    raise FileNotFoundError(f"no trained model at {policy}: run the benchmark")
                spec, model = load_exported(policy)
                scores = {}
                for phase, rows in by_phase.items():
                    fit = method_open_loop_fit(spec, model, held_out, rows=rows)
                    scores[phase] = {"frames": fit.frames, "mean": fit.mean,
                                     "relative_mse": fit.relative_mse}  # fmt: skip
                    print(f"{name} {method} {task} {phase}: {fit.mean:.3f} ({fit.frames} frames)")
                write_result_json(path, {"profile": name, "method": method, "task": task,
                                         "policy": str(policy), "data": str(held_out),
                                         "phases": scores})  # fmt: skip


def read_scores(args: Args) -> dict[tuple[str, str, str, str], float]:
    """(profile, method, task, phase) -> mean relative MSE, for every unit asked for."""
    scores = {}
    for profile in args.profiles:
        for method in args.methods:
            for task in args.tasks:
                path = unit_file(Path(args.out), profile, method, task)
                if not path.exists():
                    raise FileNotFoundError(f"no phase fit of {profile} {method} {task} at {path}")
                for phase, score in json.loads(path.read_text())["phases"].items():
                    scores[(profile, method, task, phase)] = score["mean"]
    return scores


def report(args: Args, scores: dict[tuple[str, str, str, str], float]) -> str:
    profiles, methods = args.profiles, args.methods
    lines = [
        "# The open-loop fit by phase",
        "",
        "Mean relative MSE of the executed actions on the held-out validation demonstrations "
        "(0 exact, 1 the mean action), per profile in the order "
        + ", ".join(f"`{p}`" for p in profiles)
        + ". Lower is better.",
        "",
        "| task | method | " + " | ".join(PHASES) + " |",
        "|---|---|" + "---|" * len(PHASES),
    ]
    for task in args.tasks:
        for method in methods:
            cells = [
                " / ".join(f"{scores[(p, method, task, phase)]:.3f}" for p in profiles)
                for phase in PHASES
            ]
            lines.append(f"| {TASK_FACTS[task].label} | {method_label(method)} | "
                         + " | ".join(cells) + " |")  # fmt: skip
    lines += ["", "Method against method: models (profile x task) where the first fits the "
              "phase better : where the second does, two-sided sign test p:", "",
              "| pair | " + " | ".join(PHASES) + " |", "|---|" + "---|" * len(PHASES)]  # fmt: skip
    units = [(p, t) for p in profiles for t in args.tasks]
    for i, a in enumerate(methods):
        for b in methods[i + 1 :]:
            cells = []
            for phase in PHASES:
                diffs = [scores[(p, a, t, phase)] - scores[(p, b, t, phase)] for p, t in units]
                wins, losses = sum(d < 0 for d in diffs), sum(d > 0 for d in diffs)
                cells.append(f"{wins} : {losses}, p = {mcnemar_exact(wins, losses):.2g}")
            lines.append(f"| {method_label(a)} vs {method_label(b)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(args: Args) -> None:
    if args.command == "run":
        run(args)
        return
    scores = read_scores(args)
    text = report(args, scores)
    print(text)
    if args.results_dir:
        rows = [{"profile": p, "method": m, "task": t, "phase": ph, "mean": v}
                for (p, m, t, ph), v in scores.items()]  # fmt: skip
        save_report(args.results_dir, text, {"scores": rows})


if __name__ == "__main__":
    main(tyro.cli(Args))
