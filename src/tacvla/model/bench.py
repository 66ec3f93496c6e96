"""`tacvla bench latency`: per-chunk inference latency of TacVLA's variants on this machine.

Variants (each one call per round):
- `no-tactile` (plain pi0.5), `gate-open` (TacVLA in contact), `gate-closed-skip` (no
  contact, tactile tokens dropped), `gate-closed-masked` (no contact, tokens kept masked),
  each a full `ChunkPolicy.infer` on one frame (preprocessing included);
- `kv-cached` / `kv-recompute`: sampling at pi0.5's token proportions (2 images x 256 tokens,
  ~200 prompt tokens, 36 tactile tokens, H = 50 action tokens) at the config's widths, with
  the prefix in a KV cache vs recomputed at every Euler step; `kv-cached-no-tactile` the
  same without tactile tokens; `kv-prefix` only what the cached path pays before its steps
  (the prefix embedding, vision tower included, and the cache fill);
- `train-step`: one training step (loss, backward, AdamW) of the full benchmark profile's
  TacVLA model at batch 32 (`bench_worker.training_step`; the step the benchmark's
  training stages repeat 6,000 times per model).

Every round runs every variant once, in an order rotated from round to round, so background
load hits them alike. Each call records wall time and CPU time (all threads of the process).
Times are summarized by min, median and p90. A ratio (tactile_overhead = gate-open /
no-tactile, gate_closed_skip_ratio = gate-closed-skip / no-tactile, kv_cache_speedup =
kv-recompute / kv-cached, kv_cache_bound = kv-recompute / kv-prefix: the speed-up if the
cached steps cost nothing, tactile_overhead_pi05_proportions = kv-cached /
kv-cached-no-tactile) is the ratio of the medians; its spread is the p10-p90 range of the
per-round ratios (the two calls of one round ran back to back), and a target counts as met
only when that whole range lies on the target's side ("unclear" when it straddles it).
The spread of the per-round ratios does not shrink with more rounds (that of the median
would): a claim needs steady calls, which only a quiet machine gives.

`--baseline REV` measures another commit's code in the same run: `REV`'s `src/` is
extracted to a temporary folder (`git archive`, the repository is untouched) and each
version runs in its own worker process (`bench_worker.py`), interleaved round by round;
only one process computes at a time. The JSON then holds both versions' figures, the
speed-up per variant (baseline / current, with the same spread) and the largest difference
between the two versions' actions for fixed models and noise (`reference_actions`).
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import platform
import subprocess
import sys
import tarfile
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
import torch
import tyro
from tqdm import tqdm

from tacvla import keys
from tacvla.model.bench_worker import REPLY_TAG, TRAIN_STEP, timed_call, training_step
from tacvla.model.configs import get_config
from tacvla.model.fakes import fake_batch
from tacvla.model.inference import random_policy
from tacvla.model.sampler import fill_kv_cache
from tacvla.provenance import write_result_json

# ~190 ascii tokens once the state is appended: pi0.5's 200-token prompt budget.
LONG_PROMPT = (
    "Explore inside the box until contact is established, then grasp the object and place it "
    "in the bowl. Move slowly near the walls."
)
CHUNK_VARIANTS = (
    "no-tactile",
    "gate-open",
    "gate-closed-skip",
    "gate-closed-masked",
    "gate-open-compiled",  # opt-in `torch.compile` of the steps (it compiles during warm-up)
)
# name -> (numerator variant, denominator variant, direction, target or None)
RATIOS: dict[str, tuple[str, str, Literal["<=", ">="], float | None]] = {
    "tactile_overhead": ("gate-open", "no-tactile", "<=", 1.10),
    "gate_closed_skip_ratio": ("gate-closed-skip", "no-tactile", "<=", 1.02),
    "gate_closed_masked_ratio": ("gate-closed-masked", "no-tactile", "<=", None),
    "compiled_speedup": ("gate-open", "gate-open-compiled", ">=", None),
    "kv_cache_speedup": ("kv-recompute", "kv-cached", ">=", 5.0),
    "kv_cache_bound": ("kv-recompute", "kv-prefix", ">=", None),
    "tactile_overhead_pi05_proportions": ("kv-cached", "kv-cached-no-tactile", "<=", 1.05),
}
CHUNK_TARGET_MS = 10.0  # median wall time per chunk of each `tiny` variant at 1 thread
PROFILED = ("gate-open", "kv-cached", TRAIN_STEP)
WORKER = Path(__file__).with_name("bench_worker.py")


@dataclass(frozen=True)
class LatencyArgs:
    """Per-chunk CPU latency of TacVLA's variants."""

    config: str = "tiny"
    repeats: int = 40
    warmup: int = 3
    num_steps: int = 10
    state_dim: int = 8
    action_dim: int = 7
    threads: int | None = None  # torch intra-op threads (default: torch's choice)
    kv: bool = True  # also measure the KV cache at pi0.5 token proportions
    train: bool = True  # also time one training step of the full profile's TacVLA model
    baseline: str | None = None  # a git revision measured beside this code in the same run
    profile: bool = False  # print torch profiler tables of the current code's main variants
    note: str | None = None  # recorded in the JSON (e.g. how the machine was kept quiet)
    json: Path | None = None


def _frame(batch: dict[str, Any]) -> dict[str, Any]:
    frame = {k: v[0].numpy() for k, v in batch.items() if isinstance(v, torch.Tensor)}
    frame.pop(keys.ACTION), frame.pop(keys.ACTION_IS_PAD)
    frame[keys.PROMPT] = batch[keys.PROMPT][0]
    return frame


def _variants(args: LatencyArgs) -> dict[str, Callable[[], Any]]:
    """The measured calls, by name. Worker processes of other versions call their own
    `_variants` with the same fields (`bench_worker.py`): keep its signature."""
    gated = random_policy(args.config, args.state_dim, args.action_dim)
    masked = random_policy(args.config, args.state_dim, args.action_dim)
    masked.drop_closed_tactile = False
    plain = random_policy(args.config, args.state_dim, args.action_dim, tactile_mode="none")
    compiled = random_policy(args.config, args.state_dim, args.action_dim)
    compiled.compiled = True
    for policy in (gated, masked, plain, compiled):
        policy.num_steps = args.num_steps
    config = gated.model.config
    touch = _frame(fake_batch(config, 1, args.state_dim, args.action_dim, touching=True))
    free = _frame(fake_batch(config, 1, args.state_dim, args.action_dim, touching=False))
    variants: dict[str, Callable[[], Any]] = {
        "no-tactile": lambda: plain.infer(touch),
        "gate-open": lambda: gated.infer(touch),
        "gate-closed-skip": lambda: gated.infer(free),
        "gate-closed-masked": lambda: masked.infer(free),
        "gate-open-compiled": lambda: compiled.infer(touch),
    }
    if args.kv:
        vision = dataclasses.replace(config.vision, image_size=16 * config.vision.patch_size)
        proportions: dict[str, Any] = dict(vision=vision, max_prompt_len=200, action_horizon=50)
        model = random_policy(args.config, args.state_dim, args.action_dim, **proportions).model
        plain_model = random_policy(
            args.config, args.state_dim, args.action_dim, tactile_mode="none", **proportions
        ).model
        batch = fake_batch(model.config, 1, args.state_dim, args.action_dim, touching=True)
        batch[keys.PROMPT] = [LONG_PROMPT]
        obs = model.make_observation(batch)
        variants["kv-cached"] = lambda: model.sample(obs, num_steps=args.num_steps)
        variants["kv-recompute"] = lambda: model.sample(
            obs, num_steps=args.num_steps, use_kv_cache=False
        )
        variants["kv-cached-no-tactile"] = lambda: plain_model.sample(obs, num_steps=args.num_steps)

        @torch.no_grad()
        def prefix_only() -> Any:
            return fill_kv_cache(model, model.embed_prefix(obs))

        variants["kv-prefix"] = prefix_only
    return variants


class Runner(Protocol):
    names: list[str]

    def time(self, name: str) -> dict[str, float]: ...

    def close(self) -> None: ...


class InProcess:
    """This checkout's variants in this process."""

    def __init__(self, args: LatencyArgs) -> None:
        self.variants = _variants(args)
        if args.train:
            self.variants[TRAIN_STEP] = training_step()
        self.names = list(self.variants)

    def time(self, name: str) -> dict[str, float]:
        return timed_call(self.variants[name])

    def close(self) -> None:
        pass


class Worker:
    """One version's variants in a `bench_worker.py` process importing `tacvla` from `src`."""

    def __init__(self, src: Path, args: LatencyArgs) -> None:
        options = dict(
            config=args.config,
            num_steps=args.num_steps,
            state_dim=args.state_dim,
            action_dim=args.action_dim,
            kv=args.kv,
            train=args.train,
            threads=torch.get_num_threads(),
        )
        env = {**os.environ, "PYTHONPATH": str(src)}
        self.process = subprocess.Popen(
            [sys.executable, "-P", str(WORKER), json.dumps(options)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        ready = self._reply()
        self.names, self.package = ready["ready"], ready["package"]

    def _reply(self) -> dict[str, Any]:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            if line.startswith(REPLY_TAG):
                return json.loads(line[len(REPLY_TAG) :])
        raise RuntimeError(f"latency worker exited with code {self.process.wait()}")

    def _request(self, request: dict[str, Any]) -> dict[str, Any]:
        assert self.process.stdin is not None
        self.process.stdin.write(json.dumps(request) + "\n")
        self.process.stdin.flush()
        return self._reply()

    def time(self, name: str) -> dict[str, float]:
        return self._request({"time": name})

    def reference_actions(self, config: str) -> dict[str, list[Any]]:
        return self._request({"reference": config})["actions"]

    def close(self) -> None:
        assert self.process.stdin is not None
        self.process.stdin.write(json.dumps({"quit": True}) + "\n")
        self.process.stdin.close()
        self.process.wait(timeout=60)


def repository_root() -> Path:
    return Path(__file__).resolve().parents[3]


def git_commit_of(revision: str) -> str:
    return subprocess.run(
        ["git", "rev-parse", revision],
        cwd=repository_root(),
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()


def extract_source(revision: str, into: Path) -> Path:
    """`revision`'s `src/` under `into` (from `git archive`), returned as the src path."""
    archive = subprocess.run(
        ["git", "archive", "--format=tar", revision, "src"],
        cwd=repository_root(),
        capture_output=True,
        check=True,
    ).stdout
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(into, filter="data")
    return into / "src"


def spread(values: list[float]) -> dict[str, float]:
    """min, median, p90 (and p10, max) of `values`."""
    array = np.asarray(values)
    p10, median, p90 = np.percentile(array, [10, 50, 90])
    return {
        "min": float(array.min()),
        "p10": float(p10),
        "median": float(median),
        "p90": float(p90),
        "max": float(array.max()),
    }


def verdict(low: float, high: float, direction: str, target: float | None) -> str | None:
    """ "met" / "missed" when the whole [low, high] spread is on one side of the target."""
    if target is None:
        return None
    if direction == "<=":
        return "met" if high <= target else ("missed" if low > target else "unclear")
    return "met" if low >= target else ("missed" if high < target else "unclear")


def ratio(
    numerator: list[float],
    denominator: list[float],
    direction: str = "<=",
    target: float | None = None,
) -> dict[str, Any]:
    """Ratio of the medians, the spread of the per-round ratios and the target verdict."""
    per_round = spread([a / b for a, b in zip(numerator, denominator, strict=True)])
    value = float(np.median(numerator) / np.median(denominator))
    return {
        "value": value,
        "per_round": per_round,
        "target": target and f"{direction} {target}",
        "verdict": verdict(per_round["p10"], per_round["p90"], direction, target),
    }


def measure(runners: dict[str, Runner], args: LatencyArgs) -> dict[str, dict[str, list[Any]]]:
    """{version: {variant: [timed_call results]}}, rounds interleaved across versions."""
    pairs = [(version, name) for version, runner in runners.items() for name in runner.names]
    times: dict[str, dict[str, list[Any]]] = {
        v: {n: [] for n in r.names} for v, r in runners.items()
    }
    for rep in tqdm(range(args.warmup + args.repeats), desc="latency", unit="round"):
        shift = rep % len(pairs)  # rotate so that no call always runs first (or last)
        for version, name in pairs[shift:] + pairs[:shift]:
            result = runners[version].time(name)
            if rep >= args.warmup:
                times[version][name].append(result)
    return times


def summarize(times: dict[str, list[Any]], args: LatencyArgs) -> dict[str, Any]:
    """One version's spreads, ratios and chunk-time verdicts."""
    wall = {name: [t["wall_ms"] for t in calls] for name, calls in times.items()}
    summary: dict[str, Any] = {
        "wall_ms": {name: spread(values) for name, values in wall.items()},
        "cpu_ms": {name: spread([t["cpu_ms"] for t in calls]) for name, calls in times.items()},
        "ratios": {
            key: ratio(wall[a], wall[b], direction, target)
            for key, (a, b, direction, target) in RATIOS.items()
            if a in wall and b in wall
        },
    }
    if args.config == "tiny" and torch.get_num_threads() == 1:
        summary["chunk_target"] = {
            name: {
                "median_ms": summary["wall_ms"][name]["median"],
                "target": f"median <= {CHUNK_TARGET_MS} ms",
                "verdict": "met"
                if summary["wall_ms"][name]["median"] <= CHUNK_TARGET_MS
                else "missed",
            }
            for name in CHUNK_VARIANTS
            if name in wall
        }
    return summary


def print_profiles(args: LatencyArgs) -> None:
    """torch profiler tables (self CPU time) of the current code's main variants."""
    from torch.profiler import ProfilerActivity, profile

    runner = InProcess(args)
    for name in PROFILED:
        if name not in runner.variants:
            continue
        for _ in range(2):
            runner.variants[name]()  # warm-up
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(5):
                runner.variants[name]()
        print(f"\nprofile of {name} (5 calls)")
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))


def _print_report(results: dict[str, Any]) -> None:
    versions = results["versions"]
    print(
        f"\n{'variant':<22} {'version':<9} {'median':>8} {'min':>8} {'p90':>8} {'cpu med':>8}  ms"
    )
    for name in results["wall_ms"]["current"]:
        for version in versions:
            wall = results["wall_ms"][version].get(name)
            if wall is not None:
                cpu = results["cpu_ms"][version][name]["median"]
                print(
                    f"{name:<22} {version:<9} {wall['median']:>8.2f} {wall['min']:>8.2f} "
                    f"{wall['p90']:>8.2f} {cpu:>8.2f}"
                )
    print(f"\n{'ratio':<36} {'version':<9} {'value':>7} {'p10':>7} {'p90':>7}  target / verdict")
    for key in RATIOS:
        for version in versions:
            entry = results["ratios"][version].get(key)
            if entry is not None:
                spread_ = entry["per_round"]
                print(
                    f"{key:<36} {version:<9} {entry['value']:>7.3f} {spread_['p10']:>7.3f} "
                    f"{spread_['p90']:>7.3f}  {entry['target'] or ''} {entry['verdict'] or ''}"
                )
    for name, entry in results.get("speedup_vs_baseline", {}).items():
        spread_ = entry["per_round"]
        print(
            f"speed-up {name:<27} {'':<9} {entry['value']:>7.2f} {spread_['p10']:>7.2f} "
            f"{spread_['p90']:>7.2f}"
        )


def latency(args: LatencyArgs) -> dict[str, Any]:
    """Run the benchmark, print a table, return (and optionally write) the results."""
    if args.threads:
        torch.set_num_threads(args.threads)
    get_config(args.config)  # fail early on an unknown name
    versions: dict[str, Any] = {"current": {"source": "this checkout"}}
    with tempfile.TemporaryDirectory(prefix="tacvla-baseline-") as tmp:
        runners: dict[str, Runner] = {}
        if args.baseline is None:
            runners["current"] = InProcess(args)
        else:
            commit = git_commit_of(args.baseline)
            versions["baseline"] = {"revision": args.baseline, "commit": commit}
            baseline = Worker(extract_source(commit, Path(tmp)), args)
            current = Worker(repository_root() / "src", args)
            # Where each worker imported `tacvla` from, without this machine's paths: the
            # baseline from its extracted tree, the current code from this checkout.
            extracted = Path(baseline.package).relative_to(tmp)
            versions["baseline"]["package"] = f"git archive {commit[:7]}: {extracted}"
            versions["current"]["package"] = str(
                Path(current.package).resolve().relative_to(repository_root())
            )
            runners = {"baseline": baseline, "current": current}
        try:
            times = measure(runners, args)
            differences = {}
            if args.baseline is not None:
                old = baseline.reference_actions(args.config)
                new = current.reference_actions(args.config)
                differences = {
                    case: float(np.abs(np.asarray(old[case]) - np.asarray(new[case])).max())
                    for case in old
                }
        finally:
            for runner in runners.values():
                runner.close()
    summaries = {version: summarize(times[version], args) for version in runners}
    results: dict[str, Any] = {
        "config": args.config,
        "num_steps": args.num_steps,
        "repeats": args.repeats,
        "warmup": args.warmup,
        "threads": torch.get_num_threads(),
        "machine": {
            "processor": platform.processor() or platform.machine(),
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
            "torch": torch.__version__,
        },
        "note": args.note,
        "versions": versions,
        **{
            key: {v: s[key] for v, s in summaries.items() if key in s}
            for key in summaries["current"]
        },
    }
    if args.baseline is not None:
        old_wall, new_wall = times["baseline"], times["current"]
        results["speedup_vs_baseline"] = {
            name: ratio(
                [t["wall_ms"] for t in old_wall[name]], [t["wall_ms"] for t in new_wall[name]]
            )
            for name in times["current"]
            if name in old_wall
        }
        results["max_action_difference_vs_baseline"] = differences
    _print_report(results)
    if args.profile:
        print_profiles(args)
    if args.json is not None:
        write_result_json(args.json, results)
    return results


def main(argv: list[str]) -> None:
    """`tacvla bench latency [--config tiny] [--baseline REV] [--json PATH] ...`"""
    args = tyro.extras.subcommand_cli_from_dict(
        {"latency": LatencyArgs}, args=argv, prog="tacvla bench"
    )
    latency(args)
