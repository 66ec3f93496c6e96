"""Serving overhead: loopback round trips through openpi-client vs in-process inference.

    python benchmarks/serve_latency.py --policy echo --json cache/serve_latency.json
    python benchmarks/serve_latency.py --policy tiny      # once tacvla.model.inference exists

Both columns run the same policy on the same observation in one process; the difference is
what the network path costs (msgpack-numpy both ways, validation, the worker hand-off and
the loopback socket). Target: <= 5 ms per request.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import statistics
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
import tyro
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from tqdm import tqdm

from tacvla import keys
from tacvla.interface import ChunkPolicy
from tacvla.serve.protocol import pack
from tacvla.serve.server import serve_in_background
from tacvla.serve.testing import EchoPolicy


@dataclasses.dataclass(frozen=True)
class Args:
    policy: Literal["echo", "tiny"] = "echo"
    """`echo`: model-free EchoPolicy; `tiny`: the untrained tiny TacVLA model"""
    requests: int = 200
    warmup: int = 20
    image_size: int = 224
    """camera resolution for the echo policy (the payload a real robot sends)"""
    json: Path | None = None


def _make_policy(args: Args) -> ChunkPolicy:
    if args.policy == "echo":
        return EchoPolicy(image_shape=(args.image_size, args.image_size, 3))
    from tacvla.model.inference import random_policy

    return random_policy("tiny", 8, 7, prompt="Disassemble the object from the shaft.")


def _observation(policy: ChunkPolicy, image_size: int) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    observation = {}
    for key, entry in policy.metadata["observation_spec"].items():
        if key == keys.PROMPT:
            continue
        dtype = np.dtype(entry["dtype"])
        shape = [size if size != -1 else image_size for size in entry["shape"]]  # -1: any size
        if dtype.kind == "u":
            observation[key] = rng.integers(0, 255, shape, dtype=dtype)
        else:
            observation[key] = rng.uniform(0, 1, shape).astype(dtype)
    return observation


def _time_ms(call, count: int, label: str) -> list[float]:
    samples = []
    for _ in tqdm(range(count), desc=label, leave=False):
        start = time.perf_counter()
        call()
        samples.append((time.perf_counter() - start) * 1e3)
    return samples


def _summary(samples: list[float]) -> dict[str, float]:
    ordered = sorted(samples)
    return {
        "median_ms": statistics.median(ordered),
        "p90_ms": ordered[int(0.9 * (len(ordered) - 1))],
        "mean_ms": statistics.fmean(ordered),
    }


def main(args: Args) -> dict[str, Any]:
    policy = _make_policy(args)
    observation = _observation(policy, args.image_size)
    for _ in range(args.warmup):
        policy.infer(observation)
    local = _time_ms(lambda: policy.infer(observation), args.requests, "in-process")

    server_overhead: list[float] = []
    with serve_in_background(policy) as server:
        client = WebsocketClientPolicy(server.url)
        for _ in range(args.warmup):
            client.infer(observation)

        def round_trip() -> None:
            timing = client.infer(observation)["server_timing"]
            server_overhead.append(timing["total_ms"] - timing["infer_ms"])

        remote = _time_ms(round_trip, args.requests, "loopback")
        client._ws.close()

    rows = {"in-process": _summary(local), "loopback round trip": _summary(remote)}
    rows["overhead (difference)"] = {
        name: rows["loopback round trip"][name] - rows["in-process"][name]
        for name in rows["in-process"]
    }
    rows["  of which server-side"] = _summary(server_overhead[-args.requests :])
    print(f"\npolicy={args.policy} requests={args.requests} request={len(pack(observation))} B")
    print(f"{'':24} {'median ms':>10} {'p90 ms':>10} {'mean ms':>10}")
    for name, row in rows.items():
        print(f"{name:24} {row['median_ms']:10.3f} {row['p90_ms']:10.3f} {row['mean_ms']:10.3f}")
    result = {
        "policy": args.policy,
        "requests": args.requests,
        "request_bytes": len(pack(observation)),
        "machine": platform.platform(),
        "processor": platform.processor(),
        "rows": rows,
    }
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
