"""Serving overhead: loopback round trips through openpi-client vs in-process inference.

    python benchmarks/serve_latency.py --policy echo --json cache/serve_latency.json
    python benchmarks/serve_latency.py --policy tiny      # once tacvla.model.inference exists

Both columns run the same policy on the same observation in one process, interleaved so
that load from other processes hits both alike. The serving overhead of a request is its
round trip minus the policy's own time inside the server (`server_timing.infer_ms`): what
the network path costs (msgpack-numpy both ways, validation, the worker hand-off, the
loopback socket). Target: <= 5 ms per request.
"""

from __future__ import annotations

import dataclasses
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
from tacvla.provenance import write_result_json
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
    local, remote, server_infer, server_side = [], [], [], []
    with serve_in_background(policy) as server:
        client = WebsocketClientPolicy(server.url)
        for _ in range(args.warmup):
            policy.infer(observation)
            client.infer(observation)
        # Interleaved, so that load from other processes hits both columns alike.
        for _ in tqdm(range(args.requests), desc="in-process / loopback"):
            start = time.perf_counter()
            policy.infer(observation)
            middle = time.perf_counter()
            timing = client.infer(observation)["server_timing"]
            end = time.perf_counter()
            local.append((middle - start) * 1e3)
            remote.append((end - middle) * 1e3)
            server_infer.append(timing["infer_ms"])
            server_side.append(timing["total_ms"] - timing["infer_ms"])
        client._ws.close()

    # The overhead of a request is its round trip minus the server's own inference time.
    overhead = [rt - infer for rt, infer in zip(remote, server_infer, strict=True)]
    rows = {
        "in-process infer": _summary(local),
        "loopback round trip": _summary(remote),
        "serving overhead": _summary(overhead),
        "  of which server-side": _summary(server_side),
    }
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
        write_result_json(args.json, result)
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
