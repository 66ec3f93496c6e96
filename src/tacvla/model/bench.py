"""`tacvla bench latency`: per-chunk inference latency of TacVLA's variants on this machine.

Variants are measured side by side in one run, repetitions interleaved in a rotating order
(so background load hits them alike), and summarized by their median:
- `no-tactile` (plain pi0.5), `gate-open` (TacVLA in contact), `gate-closed-skip` (no
  contact, tactile tokens dropped), `gate-closed-masked` (no contact, tokens kept masked),
  each a full `ChunkPolicy.infer` on one frame (preprocessing included);
- `kv-cached` / `kv-recompute`: sampling at pi0.5's token proportions (2 images x 256 tokens,
  ~200 prompt tokens, 36 tactile tokens, H = 50 action tokens) at the config's widths, with
  the prefix in a KV cache vs recomputed at every Euler step.
Ratios written to `--json`: tactile_overhead = gate-open / no-tactile, gate_closed_skip_ratio =
gate-closed-skip / no-tactile, kv_cache_speedup = kv-recompute / kv-cached, and
tactile_overhead_pi05_proportions = kv-cached / kv-cached-no-tactile (in contact, model only).
"""

from __future__ import annotations

import dataclasses
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import tyro
from tqdm import tqdm

from tacvla import keys
from tacvla.model.configs import get_config
from tacvla.model.fakes import fake_batch
from tacvla.model.inference import random_policy
from tacvla.provenance import write_result_json

# ~190 ascii tokens once the state is appended: pi0.5's 200-token prompt budget.
LONG_PROMPT = (
    "Explore inside the box until contact is established, then grasp the object and place it "
    "in the bowl. Move slowly near the walls."
)


@dataclass(frozen=True)
class LatencyArgs:
    """Per-chunk CPU latency of TacVLA's variants."""

    config: str = "tiny"
    repeats: int = 15
    warmup: int = 2
    num_steps: int = 10
    state_dim: int = 8
    action_dim: int = 7
    threads: int | None = None  # torch intra-op threads (default: torch's choice)
    kv: bool = True  # also measure the KV cache at pi0.5 token proportions
    json: Path | None = None


def _frame(batch: dict[str, Any]) -> dict[str, Any]:
    frame = {k: v[0].numpy() for k, v in batch.items() if isinstance(v, torch.Tensor)}
    frame.pop(keys.ACTION), frame.pop(keys.ACTION_IS_PAD)
    frame[keys.PROMPT] = batch[keys.PROMPT][0]
    return frame


def _variants(args: LatencyArgs) -> dict[str, Callable[[], Any]]:
    gated = random_policy(args.config, args.state_dim, args.action_dim)
    masked = random_policy(args.config, args.state_dim, args.action_dim)
    masked.drop_closed_tactile = False
    plain = random_policy(args.config, args.state_dim, args.action_dim, tactile_mode="none")
    for policy in (gated, masked, plain):
        policy.num_steps = args.num_steps
    config = gated.model.config
    touch = _frame(fake_batch(config, 1, args.state_dim, args.action_dim, touching=True))
    free = _frame(fake_batch(config, 1, args.state_dim, args.action_dim, touching=False))
    variants: dict[str, Callable[[], Any]] = {
        "no-tactile": lambda: plain.infer(touch),
        "gate-open": lambda: gated.infer(touch),
        "gate-closed-skip": lambda: gated.infer(free),
        "gate-closed-masked": lambda: masked.infer(free),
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
    return variants


def latency(args: LatencyArgs) -> dict[str, Any]:
    """Run the benchmark, print a table, return (and optionally write) the results."""
    if args.threads:
        torch.set_num_threads(args.threads)
    get_config(args.config)  # fail early on an unknown name
    variants = _variants(args)
    times: dict[str, list[float]] = {name: [] for name in variants}
    names = list(variants)
    for rep in tqdm(range(args.warmup + args.repeats), desc="latency", unit="round"):
        # Rotate the order each round so that no variant always runs first (or last).
        for name in names[rep % len(names) :] + names[: rep % len(names)]:
            start = time.perf_counter()
            variants[name]()
            if rep >= args.warmup:
                times[name].append((time.perf_counter() - start) * 1000)
    median = {name: statistics.median(t) for name, t in times.items()}
    results: dict[str, Any] = {
        "config": args.config,
        "num_steps": args.num_steps,
        "repeats": args.repeats,
        "threads": torch.get_num_threads(),
        "machine": platform.processor() or platform.machine(),
        "median_ms": median,
        "min_ms": {name: min(t) for name, t in times.items()},
        "tactile_overhead": median["gate-open"] / median["no-tactile"],
        "gate_closed_skip_ratio": median["gate-closed-skip"] / median["no-tactile"],
        "gate_closed_masked_ratio": median["gate-closed-masked"] / median["no-tactile"],
    }
    if args.kv:
        results["kv_cache_speedup"] = median["kv-recompute"] / median["kv-cached"]
        results["tactile_overhead_pi05_proportions"] = (
            median["kv-cached"] / median["kv-cached-no-tactile"]
        )
    print(f"{'variant':<20} {'median ms':>10} {'min ms':>10}")
    for name in variants:
        print(f"{name:<20} {median[name]:>10.1f} {results['min_ms'][name]:>10.1f}")
    for key in (
        "tactile_overhead",
        "gate_closed_skip_ratio",
        "kv_cache_speedup",
        "tactile_overhead_pi05_proportions",
    ):
        if key in results:
            print(f"{key:<24} {results[key]:.3f}")
    if args.json is not None:
        write_result_json(args.json, results)
    return results


def main(argv: list[str]) -> None:
    """`tacvla bench latency [--config tiny] [--json PATH] ...`"""
    args = tyro.extras.subcommand_cli_from_dict(
        {"latency": LatencyArgs}, args=argv, prog="tacvla bench"
    )
    latency(args)
