"""Evaluation throughput: episodes/s of 1 and 2 worker processes, and where an episode's
time goes.

    python benchmarks/eval_throughput.py POLICY --json results/bench/eval_throughput.json

Every variant evaluates the same policy on the same seeds (tight_shaft, nominal, 96 px
cameras), in interleaved rounds so that load from other processes hits all alike:

- `1 worker`: `tacvla.evaluate` in this process, one thread per pool as `tacvla eval
  --workers 1` runs (`1 worker, torch on every core`, on request, is how it ran before);
- `2 workers`: the spawned pool, each worker single-threaded (`tacvla.threads`);
- `2 workers, before`: the same pool with the thread pools the workers had before the fix
  (torch 1 thread, OpenBLAS and llvmpipe at their defaults: one thread per core).

Episodes/s counts the whole `evaluate` call, worker start-up and policy loading included;
"after start-up" leaves out the seconds before the first episode began (spawning, imports,
loading the policy), which a benchmark stage of hundreds of episodes pays once.
CPU columns are the processes' user and system seconds (system time is the spinning). The
time split runs one episode in this process with one thread per pool, as a worker does:
physics (`env.advance`), rendering (both cameras), policy (`infer`), the broker's own work
and the rest (tactile pad, state, the loop). `--beside-load` runs a torch process on its
default threads next to every variant (a stand-in for a training job). Goal: >= 1.8x.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import tyro

from tacvla.evaluate import EvalPlan, PolicySource, evaluate, run_episode, runner
from tacvla.evaluate.report import append_record, read_records
from tacvla.evaluate.runner import EnvNeeds, sim_env
from tacvla.methods import load_exported
from tacvla.provenance import write_result_json
from tacvla.serve.broker import ActionChunkBroker
from tacvla.threads import ThreadLimits, available_cores, limit_process_threads, process_defaults

BEFORE = ThreadLimits(torch=1, blas=available_cores(), render=None)  # the pre-fix workers
# name -> (workers, each worker's limits, torch threads of this process when it runs alone)
VARIANTS: dict[str, tuple[int, ThreadLimits, int]] = {
    "1 worker": (1, ThreadLimits(), 1),
    "1 worker, torch on every core": (1, ThreadLimits(torch=None), available_cores()),
    "2 workers": (2, ThreadLimits(), 1),
    "2 workers, before": (2, BEFORE, 1),
}
DEFAULT_VARIANTS = ("1 worker", "2 workers", "2 workers, before")
LOAD_CODE = "import torch\nx = torch.randn(512, 512)\nwhile True: x @ x"


@dataclasses.dataclass(frozen=True)
class Args:
    policy: tyro.conf.Positional[str]
    """exported policy folder (a tiny TacVLA for a meaningful policy share)"""
    task: str = "tight_shaft"
    episodes: int = 20
    max_steps: int = 100
    rounds: int = 2
    image_size: int = 96
    variants: tuple[str, ...] = DEFAULT_VARIANTS
    beside_load: bool = False
    note: str = ""
    """free text kept in the JSON (how the machine was shared)"""
    json: Path | None = None


def _cpu_seconds() -> tuple[float, float]:
    self_, children = (
        resource.getrusage(w) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
    )
    return self_.ru_utime + children.ru_utime, self_.ru_stime + children.ru_stime


def run_variant(args: Args, name: str, scratch: Path) -> dict[str, float]:
    workers, limits, own_torch_threads = VARIANTS[name]
    torch.set_num_threads(own_torch_threads)
    plan = EvalPlan(
        cells=((args.task, "nominal"),),
        seeds=tuple(range(1_000_000, 1_000_000 + args.episodes)),
        max_steps=args.max_steps,
        image_size=args.image_size,
        workers=workers,
        worker_threads=limits,
    )
    output = scratch / name.replace(" ", "_").replace(",", "")
    shutil.rmtree(output, ignore_errors=True)
    load = subprocess.Popen([sys.executable, "-c", LOAD_CODE]) if args.beside_load else None
    finished: list[float] = []  # when each record was written (the runner's append_record)

    def stamped(path: Path, record: Any) -> None:
        finished.append(time.perf_counter())
        append_record(path, record)

    runner.append_record = stamped
    user0, sys0 = _cpu_seconds()
    start = time.perf_counter()
    try:
        records = evaluate(PolicySource(checkpoint=args.policy), plan, output)
    finally:
        wall = time.perf_counter() - start
        runner.append_record = append_record
        load_user = load_sys = 0.0
        if load is not None:  # a waited-for child too: its CPU is not the evaluation's
            load.kill()
            _, _, usage = os.wait4(load.pid, 0)
            load_user, load_sys = usage.ru_utime, usage.ru_stime
    user1, sys1 = _cpu_seconds()
    user1, sys1 = user1 - load_user, sys1 - load_sys
    episode_s = [r.wall_s for r in records]
    # Records come back in the order they finished; the first began wall_s before it ended.
    startup = finished[0] - records_in_order(output)[0].wall_s - start
    return {
        "episodes_per_s": len(records) / wall,
        "startup_s": startup,
        "episodes_per_s_after_startup": len(records) / (wall - startup),
        "wall_s": wall,
        "user_s": user1 - user0,
        "sys_s": sys1 - sys0,
        "episode_s_median": statistics.median(episode_s),
        "episode_s_max": max(episode_s),
        "steps": sum(r.steps for r in records),
    }


def records_in_order(output: Path) -> list[Any]:
    return read_records(output / runner.EPISODES_FILE)


class Stopwatch:
    """Seconds spent inside wrapped callables, per label."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    def wrap(self, label: str, function: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*a: Any, **kw: Any) -> Any:
            start = time.perf_counter()
            try:
                return function(*a, **kw)
            finally:
                self.seconds[label] += time.perf_counter() - start

        return timed


def time_split(args: Args) -> dict[str, Any]:
    """One episode in this process, single-threaded like a worker: where its time goes."""
    limit_process_threads(ThreadLimits())
    method, model = load_exported(args.policy)
    policy = method.wrap(model)
    needs = EnvNeeds(method.point_cloud, method.environment_state)
    env, prompt = sim_env(args.task, "nominal", args.image_size, needs)
    watch = Stopwatch()
    env.advance = watch.wrap("physics", env.advance)
    env._image = watch.wrap("rendering", env._image)
    policy.infer = watch.wrap("policy", policy.infer)
    # run_episode builds its own broker: time the class's step (the policy's time inside it
    # is taken out below).
    broker_step = ActionChunkBroker.step
    ActionChunkBroker.step = watch.wrap("broker (with policy)", broker_step)
    try:
        run_episode(policy, env, 1_000_000, method.execute_steps(model.config), prompt, 1)
        watch.seconds.clear()  # the first chunk warms up torch; time a fresh episode
        fields = run_episode(
            policy, env, 1_000_001, method.execute_steps(model.config), prompt, args.max_steps
        )
    finally:
        ActionChunkBroker.step = broker_step
    seconds = dict(watch.seconds)
    broker = seconds.pop("broker (with policy)") - seconds["policy"]
    split = {**seconds, "broker": broker}
    split["other"] = fields["wall_s"] - sum(split.values())
    return {
        "method": method.name,
        "steps": fields["steps"],
        "wall_s": fields["wall_s"],
        "split_s": split,
    }


def main() -> None:
    args = tyro.cli(Args)
    limit_process_threads(process_defaults())  # as the `tacvla` command starts
    unknown = sorted(set(args.variants) - set(VARIANTS))
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; expected some of {list(VARIANTS)}")
    runs: dict[str, list[dict[str, float]]] = {name: [] for name in args.variants}
    with tempfile.TemporaryDirectory(prefix="eval_throughput_") as scratch:
        for round_ in range(args.rounds):
            for name in args.variants if round_ % 2 == 0 else reversed(args.variants):
                runs[name].append(run_variant(args, name, Path(scratch)))
                print(
                    f"round {round_ + 1} {name}: {runs[name][-1]['episodes_per_s']:.3f} episodes/s"
                )
    split = time_split(args)

    def median(name: str, key: str) -> float:
        return statistics.median(run[key] for run in runs[name])

    base = median(args.variants[0], "episodes_per_s")
    print(
        f"\n{args.episodes} episodes of {args.task} (<= {args.max_steps} steps, "
        f"{args.image_size} px), {args.rounds} interleaved rounds, medians; "
        f"{available_cores()} cores{', beside a torch load' if args.beside_load else ''}"
    )
    steady_base = median(args.variants[0], "episodes_per_s_after_startup")
    print(
        f"| variant | episodes/s | vs {args.variants[0]} | after start-up | vs | start-up s "
        "| wall s | user s | sys s | episode s median / max |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name in args.variants:
        rate, steady = median(name, "episodes_per_s"), median(name, "episodes_per_s_after_startup")
        print(
            f"| {name} | {rate:.3f} | {rate / base:.2f}x | {steady:.3f} | "
            f"{steady / steady_base:.2f}x | {median(name, 'startup_s'):.1f} | "
            f"{median(name, 'wall_s'):.1f} | "
            f"{median(name, 'user_s'):.1f} | {median(name, 'sys_s'):.1f} | "
            f"{median(name, 'episode_s_median'):.2f} / {median(name, 'episode_s_max'):.2f} |"
        )
    total = split["wall_s"]
    print(
        f"\none episode, one thread per pool ({split['method']}, {split['steps']} steps, "
        f"{total:.2f} s)"
    )
    print("| part | s | share |\n| --- | --- | --- |")
    for part, seconds in split["split_s"].items():
        print(f"| {part} | {seconds:.3f} | {seconds / total:.0%} |")
    if args.json is not None:
        result = {
            "task": args.task,
            "policy": args.policy,
            "episodes": args.episodes,
            "max_steps": args.max_steps,
            "image_size": args.image_size,
            "rounds": args.rounds,
            "beside_load": args.beside_load,
            "cores": available_cores(),
            "machine": platform.platform(),
            "processor": _cpu_model(),
            "note": args.note,
            "variants": {
                name: {"median": {k: median(name, k) for k in runs[name][0]}, "runs": runs[name]}
                for name in args.variants
            },
            "speedup_vs_first": {
                name: median(name, "episodes_per_s") / base for name in args.variants
            },
            "speedup_vs_first_after_startup": {
                name: median(name, "episodes_per_s_after_startup") / steady_base
                for name in args.variants
            },
            "episode_split": split,
        }
        print(f"wrote {write_result_json(args.json, result)}")


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "egl")
    main()
