"""The plan printed before a run, with a time estimate from the per-unit costs measured on
this machine (`costs.json` beside the profiles' caches, kept across profiles)."""

from __future__ import annotations

from pathlib import Path

from tacvla.benchmark.cache import read_json, update_json
from tacvla.benchmark.profiles import Profile
from tacvla.serve.broker import PAPER_EXECUTION
from tacvla.threads import available_cores

COSTS_FILE = "costs.json"  # measured per-unit costs, kept across profiles for estimates
# Used until a run on this machine has measured its own (REFERENCE section 7 and the first
# runs on 2 CPU cores): seconds per collected demo, per training step at batch 32, per
# control step of an evaluation episode in one process (`results/full_flow/episodes.jsonl`:
# 0.010-0.036 s per method, median 0.012).
# Also: seconds a training stage spends outside its steps (building the model, decoding
# the frames, exporting), and per frame of the open-loop fit (loading the policy included).
DEFAULT_COSTS = {
    "collect": 3.0,
    "train": 0.5,
    "eval_step": 0.015,
    "train_setup": 10.0,
    "fit_frame": 0.1,
}
# Each extra worker's share of one process's episodes/s, until a stage has measured its
# pool (`pool_key`): `results/bench/eval_throughput.json` measured 2 workers at 1.50x one
# after start-up on the quiet 2-core machine.
DEFAULT_EVAL_EFFICIENCY = 0.5
LONGEST_EPISODE = 150  # steps; failed episodes run to their task's time limit


def eval_workers(profile: Profile) -> int:
    """The evaluation processes a run of `profile` uses (one per core unless it says)."""
    return profile.eval_workers or available_cores()


def eval_cost_id(profile: Profile, method: str) -> str:
    """A method's name in the evaluation costs: an execution that re-plans more often costs
    more per control step than the paper's broker, so each keeps its own measurements."""
    default = profile.execution == PAPER_EXECUTION
    return method if default else f"{method}@{profile.execution.name}"


def pool_key(method: str, workers: int) -> str:
    """The costs.json key of a whole evaluation stage's seconds per control step."""
    return f"eval_pool_step/{method}/workers{workers}"


def format_plan(profile: Profile, costs: dict[str, float], skipped: list[str]) -> str:
    """The stages with their unit counts and an estimate from measured per-unit costs."""
    units = len(profile.unit_names())
    cells = profile.cells()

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

    workers = eval_workers(profile)

    def side_by_side(jobs: int) -> int:
        # How many of `jobs` equal pool jobs run at once (the pool collects and fits).
        return max(1, min(workers, jobs))

    collect_s = sum(
        costs.get(f"collect/{t}", DEFAULT_COSTS["collect"])
        * (profile.demos_per_task + profile.validation_demos)
        for t in profile.tasks
    ) / side_by_side(2 * len(profile.tasks))
    train_s = {
        m: units
        * (
            profile.train_steps * step_cost(m)
            + costs.get(f"train_setup/{m}", DEFAULT_COSTS["train_setup"])
        )
        for m in profile.methods
    }
    fit_s = {
        m: len(profile.tasks)
        * 2
        * profile.fit_frames
        * costs.get(f"fit_frame/{m}", DEFAULT_COSTS["fit_frame"])
        / side_by_side(len(profile.tasks) if units == 1 else 1)
        for m in profile.methods
    }
    steps = profile.max_steps or LONGEST_EPISODE

    def eval_step_cost(method: str) -> float:
        # A stage measured with this many workers, else one worker's cost over the pool.
        key = eval_cost_id(profile, method)
        if pool_key(key, workers) in costs:
            return costs[pool_key(key, workers)]
        single = costs.get(f"eval_step/{key}", DEFAULT_COSTS["eval_step"])
        return single / (1 + (workers - 1) * DEFAULT_EVAL_EFFICIENCY)

    eval_s = {m: len(cells) * profile.episodes * steps * eval_step_cost(m) for m in profile.methods}
    total = collect_s + sum(train_s.values()) + sum(eval_s.values()) + sum(fit_s.values())
    lines = [
        f"benchmark `{profile.name}`: {profile.protocol_text()}",
        f"  tasks {', '.join(profile.tasks)}"
        + (f" (skipped: {', '.join(skipped)})" if skipped else ""),
        f"  collect  {len(profile.tasks)} x {profile.demos_per_task} demos"
        f" + {profile.validation_demos} held out ~{collect_s / 60:.1f} min",
    ]
    for m in profile.methods:
        lines.append(
            f"  {m:<17} train {units} x {profile.train_steps} steps ~{train_s[m] / 60:.1f} min, "
            f"eval {len(cells)} cells x {profile.episodes} ~{eval_s[m] / 60:.1f} min, "
            f"fit ~{fit_s[m] / 60:.1f} min"
        )
    lines.append(f"  evaluation in {workers} worker process{'es' if workers > 1 else ''}")
    lines.append(f"  estimated total ~{total / 60:.0f} min (finished stages are skipped)")
    return "\n".join(lines)


def read_costs(root: Path) -> dict[str, float]:
    return read_json(root / COSTS_FILE)


def record_cost(root: Path, key: str, seconds: float) -> None:
    # Keep the best measurement: a run sharing the cores with other jobs measures the load,
    # not the work, and would inflate every later estimate.
    def keep_best(costs: dict) -> None:
        costs[key] = round(min(seconds, costs.get(key, seconds)), 4)

    update_json(root / COSTS_FILE, keep_best)
