"""The stages of one benchmark run: collect, train, evaluate and fit, each skipped when its
done-marker exists, then the report. With more than one evaluation worker, one pool of
them (`worker_pool`) serves the whole run: it collects the tasks' datasets side by side,
runs every method's episodes and its open-loop fits; training runs in this process."""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Callable
from multiprocessing.pool import Pool
from pathlib import Path
from typing import TypeVar

from tqdm import tqdm

from tacvla import provenance
from tacvla.benchmark.cache import (
    check_cache,
    check_clean,
    done,
    mark_done,
    read_json,
    stage_clock,
    write_json,
)
from tacvla.benchmark.costs import (
    eval_cost_id,
    eval_workers,
    format_plan,
    pool_key,
    read_costs,
    record_cost,
)
from tacvla.benchmark.profiles import Profile
from tacvla.benchmark.report import write_results
from tacvla.evaluate import EvalPlan, PolicySource, eval_seeds, evaluate
from tacvla.evaluate.report import read_records
from tacvla.evaluate.runner import EPISODES_FILE, worker_pool

T = TypeVar("T")


def run_benchmark(
    profile: Profile,
    cache_root: Path,
    results_root: Path,
    command: str,
    plan_only: bool = False,
    require_clean: bool = False,
) -> Path | None:
    """Every stage of `profile`, skipping finished ones; returns `results/<profile>/`.
    `require_clean`: see `BenchmarkArgs.require_clean`."""
    started = time.perf_counter()
    cache = cache_root / profile.cache_name
    available, skipped = _available_tasks(profile.tasks)
    profile = dataclasses.replace(profile, tasks=available)
    costs = read_costs(cache_root)
    print(format_plan(profile, costs, skipped))
    if plan_only:
        return None
    check_cache(profile, cache)
    if require_clean:
        check_clean(profile, cache)
    workers = eval_workers(profile)
    with contextlib.ExitStack() as stack:
        # One pool for the whole run: its workers import torch and the simulator once (5-10 s
        # a process) and collect, evaluate and fit side by side; training runs here.
        pool = stack.enter_context(worker_pool(workers)) if workers > 1 else None
        collections = [(task, validation) for validation in (False, True) for task in available]
        roots = _in_pool(
            pool,
            _collect,
            [(profile, cache, task, cache_root, validation) for task, validation in collections],
            "collect",
        )
        datasets = dict(zip(available, roots[: len(available)], strict=True))
        held_out = dict(zip(available, roots[len(available) :], strict=True))
        for method in profile.methods:
            for unit, unit_roots in _training_units(profile, datasets):
                policy = _train(profile, cache, method, unit, unit_roots, cache_root)
                _evaluate(profile, cache, method, unit, policy, cache_root, pool)
                fits = [
                    (profile, cache, method, task, policy, (root, held_out[task]), cache_root)
                    for task, root in datasets.items()
                    if unit in ("all", task)
                ]
                _in_pool(pool, _fit, fits, f"fit {method}")
    wall_s = time.perf_counter() - started
    return write_results(profile, cache, results_root / profile.name, command, wall_s, skipped)


def _in_pool(pool: Pool | None, stage: Callable[..., T], calls: list[tuple], desc: str) -> list[T]:
    # `stage(*args)` for every args in `calls`, in the pool's workers when there is one (the
    # stages clock and mark themselves: the ledger is locked, the markers are files).
    if pool is None:
        return [stage(*args) for args in calls]
    with tqdm(total=len(calls), desc=desc, dynamic_ncols=True) as bar:
        pending = [
            pool.apply_async(stage, args, callback=lambda _: bar.update(1)) for args in calls
        ]
        return [result.get() for result in pending]


def _collect(
    profile: Profile, cache: Path, task: str, root: Path, validation: bool = False
) -> Path:
    from tacvla.data.collect import CollectConfig, collect
    from tacvla.data.seeds import DEMO_SEED_START, VALIDATION_SEED_START

    folder, stage = ("validation", "validation") if validation else ("data", "collect")
    out = cache / folder / task
    if not done(out):
        with stage_clock(cache, f"{stage}/{task}"):
            report = collect(
                CollectConfig(
                    task=task,
                    episodes=profile.validation_demos if validation else profile.demos_per_task,
                    out=out,
                    seed_start=VALIDATION_SEED_START if validation else DEMO_SEED_START,
                    image_size=profile.image_size,
                    point_cloud=True,  # one dataset serves every method, DP3 included
                    perturb_std=0.0 if validation else profile.demo_perturb_std,
                    lossless_video=profile.lossless_video,
                    position_steps=profile.position_steps,
                )
            )
        if report.saved:
            record_cost(root, f"collect/{task}", report.seconds_per_episode)
        mark_done(out)
    return out


def _training_units(profile: Profile, datasets: dict[str, Path]) -> list[tuple[str, list[str]]]:
    # (unit name, dataset roots) for every model to train.
    return [
        (unit, [str(p) for task, p in datasets.items() if unit in ("all", task)])
        for unit in profile.unit_names()
    ]


def _train(
    profile: Profile, cache: Path, method: str, unit: str, roots: list[str], root: Path
) -> Path:
    from tacvla.train import TrainConfig, train_on_datasets
    from tacvla.train.loop import POLICY_DIR
    from tacvla.train.metrics import read_metrics

    output = cache / profile.train_stage / method / unit
    if not done(output):
        config = TrainConfig(
            method=method,
            model_config=profile.model_configs.get(method),
            model_override=profile.model_overrides.get(method, ()),
            datasets=tuple(roots),
            output_dir=str(output),
            steps=profile.train_steps,
            batch_size=profile.batch_size,
            lr=profile.learning_rates.get(method),
            warmup_steps=profile.warmup_steps,
            ema_decay=profile.ema_decay_of(method),
            save_every=max(1, min(500, profile.train_steps // 4)),
            export_every=profile.export_every,
            log_every=max(1, min(10, profile.train_steps // 10)),
            seed=profile.train_seed,
            resume=True,
        )
        from_scratch = not (output / "metrics.jsonl").exists()
        with stage_clock(cache, f"{profile.train_stage}/{method}/{unit}") as clock:
            train_on_datasets(config)
        stage_s = clock.seconds
        rates = [r["samples_per_s"] for r in read_metrics(output / "metrics.jsonl")[1:]]
        if rates:
            per_step = profile.batch_size / (sum(rates) / len(rates))
            record_cost(root, f"train/{method}/batch{profile.batch_size}", per_step)
            if from_scratch:  # building the model, decoding the frames, exporting
                setup_s = max(0.0, stage_s - profile.train_steps * per_step)
                record_cost(root, f"train_setup/{method}", setup_s)
        mark_done(output)
    return output / POLICY_DIR


def _evaluate(
    profile: Profile,
    cache: Path,
    method: str,
    unit: str,
    policy: Path,
    root: Path,
    pool: Pool | None,
) -> None:
    output = cache / profile.eval_stage / method
    marker = output / unit
    if done(marker):
        return
    plan = EvalPlan(
        cells=tuple((t, c) for t, c in profile.cells() if unit in ("all", t)),
        seeds=eval_seeds(profile.episodes),
        execution=profile.execution,
        max_steps=profile.max_steps,
        image_size=profile.image_size,
        position_steps=profile.position_steps,
        workers=eval_workers(profile),
        method_label=method,
        videos=2,  # the first seed of the first two nominal cells
    )
    before = len(read_records(output / EPISODES_FILE))
    with stage_clock(cache, f"{profile.eval_stage}/{method}/{unit}") as clock:
        evaluate(PolicySource(checkpoint=str(policy)), plan, output, pool)
    stage_s = clock.seconds
    new = read_records(output / EPISODES_FILE)[before:]
    steps = sum(r.steps for r in new)
    if steps > 0:  # seconds per control step: one worker's (policy + simulation), the pool's
        key = eval_cost_id(profile, method)
        record_cost(root, f"eval_step/{key}", sum(r.wall_s for r in new) / steps)
        record_cost(root, pool_key(key, plan.workers), stage_s / steps)
    mark_done(marker)


def _fit(
    profile: Profile,
    cache: Path,
    method: str,
    task: str,
    policy: Path,
    data: tuple[Path, Path],
    root: Path,
) -> None:
    # The open-loop fit on the (training, held-out) demonstrations of one task.
    from tacvla.evaluate.open_loop import method_open_loop_fit
    from tacvla.methods import load_exported

    output = cache / profile.fit_stage / method / f"{task}.json"
    cached = read_json(output)
    if cached.get("frames_asked") == profile.fit_frames and "held_out" in cached:
        return
    record: dict[str, object] = {
        "frames_asked": profile.fit_frames,
        "commit": provenance.git_commit(),
    }
    frames = 0
    with stage_clock(cache, f"{profile.fit_stage}/{method}/{task}") as clock:
        spec, model = load_exported(policy)
        for split, dataset in zip(("train", "held_out"), data, strict=True):
            fit = method_open_loop_fit(spec, model, dataset, frames=profile.fit_frames)
            record[split] = {**dataclasses.asdict(fit), "mean": fit.mean}
            frames += fit.frames
    record_cost(root, f"fit_frame/{method}", clock.seconds / frames)
    write_json(output, record)


def _available_tasks(tasks: tuple[str, ...]) -> tuple[tuple[str, ...], list[str]]:
    from tacvla.sim import TASKS

    return tuple(t for t in tasks if t in TASKS), [t for t in tasks if t not in TASKS]
