"""Serving overhead: loopback round trips through openpi-client vs in-process inference;
with `--clients`, many robots on one server with micro-batching off and on.

    python benchmarks/serve_latency.py --policy echo --json cache/serve_latency.json
    python benchmarks/serve_latency.py --policy tiny
    python benchmarks/serve_latency.py --policy tiny --clients 1 16 64 --json ...

Both columns run the same policy on the same observation in one process, interleaved so
that load from other processes hits both alike. The serving overhead of a request is its
round trip minus the policy's own time inside the server (`server_timing.infer_ms`): what
the network path costs (msgpack-numpy both ways, validation, the worker hand-off, the
loopback socket). Target: <= 5 ms per request.

`--clients N ...`: the server runs in its own process (as `tacvla serve` does) and N
openpi clients, one thread each, send requests back to back for `--seconds`; each row gives
the total throughput and the per-request latency, once with `max_batch=1` (one request
per forward pass, openpi's behaviour) and once with `max_batch=N` (micro-batching), side
by side. The gate for turning batching on by default: >= 2x the throughput at 16 clients,
and a lone client's median latency at most 10% higher.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import platform
import statistics
import threading
import time
from collections.abc import Sequence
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
    clients: tuple[int, ...] = ()
    """concurrency mode: these numbers of simultaneous clients (e.g. 1 16 64)"""
    seconds: float = 15.0
    """concurrency mode: how long each row's clients send requests"""
    batch_window_ms: float = 2.0
    """concurrency mode: the batching window with micro-batching on"""
    note: str = ""
    """free text recorded in the JSON (e.g. how the machine was kept quiet)"""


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


def _serve_child(args: Args, max_batch: int, ready: Any, stop: Any) -> None:
    """The server process of the concurrency mode."""
    from tacvla.serve.server import BackgroundServer, PolicyServer

    server = PolicyServer(
        _make_policy(args), port=0, max_batch=max_batch, batch_window_ms=args.batch_window_ms
    )
    background = BackgroundServer(server)
    background.start()
    ready.put(background.url)
    stop.wait()
    background.stop()


def _client_loop(
    url: str,
    observation: dict[str, Any],
    until: float,
    latencies: list[float],
    batch_sizes: list[int],
) -> None:
    client = WebsocketClientPolicy(url)
    client.infer(observation)  # warm-up, not counted
    while time.perf_counter() < until:
        start = time.perf_counter()
        reply = client.infer(observation)
        latencies.append((time.perf_counter() - start) * 1e3)
        batch_sizes.append(reply["server_timing"]["batch_size"])
    client._ws.close()


def _concurrency_row(
    args: Args, clients: int, max_batch: int, observation: dict[str, Any]
) -> dict[str, Any]:
    context = multiprocessing.get_context("spawn")
    ready, stop = context.Queue(), context.Event()
    child = context.Process(target=_serve_child, args=(args, max_batch, ready, stop))
    child.start()
    try:
        url = ready.get(timeout=120)
        # Warm the model (first calls allocate) before any client is timed.
        warm = WebsocketClientPolicy(url)
        for _ in range(args.warmup):
            warm.infer(observation)
        warm._ws.close()
        per_client: list[list[float]] = [[] for _ in range(clients)]
        batch_sizes: list[int] = []  # list.append is atomic: the threads share it
        start = time.perf_counter()
        until = start + args.seconds
        threads = [
            threading.Thread(
                target=_client_loop, args=(url, observation, until, samples, batch_sizes)
            )
            for samples in per_client
        ]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        elapsed = time.perf_counter() - start
    finally:
        stop.set()
        child.join(30)
    latencies = sorted(sample for samples in per_client for sample in samples)
    return {
        "clients": clients,
        "max_batch": max_batch,
        "requests": len(latencies),
        "throughput_per_s": len(latencies) / elapsed,
        "median_ms": statistics.median(latencies),
        "p99_ms": latencies[int(0.99 * (len(latencies) - 1))],
        "slowest_client_requests": min(len(samples) for samples in per_client),
        "mean_batch_size": statistics.fmean(batch_sizes),
    }


def concurrency(args: Args, clients: Sequence[int]) -> dict[str, Any]:
    """Rows for `--clients`: each client count with batching off, then on."""
    observation = _observation(_make_policy(args), args.image_size)
    rows = []
    for count in clients:
        for max_batch in (1, count) if count > 1 else (1, 16):
            row = _concurrency_row(args, count, max_batch, observation)
            rows.append(row)
            print(
                f"clients={count:3d} max_batch={max_batch:3d}: "
                f"{row['throughput_per_s']:7.1f} req/s  median {row['median_ms']:8.1f} ms  "
                f"p99 {row['p99_ms']:8.1f} ms  ({row['requests']} requests, "
                f"mean batch {row['mean_batch_size']:.1f})"
            )
    print(
        f"\n{'clients':>7} {'req/s off':>10} {'req/s on':>10} {'gain':>6} "
        f"{'median off':>11} {'median on':>10} {'p99 off':>9} {'p99 on':>9}"
    )
    table = []
    for count in clients:
        off, on = (row for row in rows if row["clients"] == count)
        gain = on["throughput_per_s"] / off["throughput_per_s"]
        table.append({"clients": count, "off": off, "on": on, "throughput_gain": gain})
        print(
            f"{count:7d} {off['throughput_per_s']:10.1f} {on['throughput_per_s']:10.1f} "
            f"{gain:5.2f}x {off['median_ms']:11.1f} {on['median_ms']:10.1f} "
            f"{off['p99_ms']:9.1f} {on['p99_ms']:9.1f}"
        )
    result: dict[str, Any] = {
        "policy": args.policy,
        "mode": "concurrency",
        "seconds_per_row": args.seconds,
        "batch_window_ms": args.batch_window_ms,
        "request_bytes": len(pack(observation)),
        "machine": platform.platform(),
        "cpu_count": multiprocessing.cpu_count(),
        "note": args.note,
        "rows": table,
    }
    by_clients = {entry["clients"]: entry for entry in table}
    if 1 in by_clients and 16 in by_clients:
        lone = by_clients[1]
        result["gate"] = {
            "throughput_gain_at_16": by_clients[16]["throughput_gain"],
            "lone_client_median_change": lone["on"]["median_ms"] / lone["off"]["median_ms"] - 1,
            "met": by_clients[16]["throughput_gain"] >= 2.0
            and lone["on"]["median_ms"] <= 1.1 * lone["off"]["median_ms"],
        }
        print(f"gate: {result['gate']}")
    if args.json is not None:
        write_result_json(args.json, result)
    return result


def main(args: Args) -> dict[str, Any]:
    if args.clients:
        return concurrency(args, args.clients)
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
