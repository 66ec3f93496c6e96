"""Clients that send but never read, against a fresh server (issue #11, section 2).

    python benchmarks/serve_attack.py --json results/bench/serve_attack.json

The server runs in its own process (the tiny untrained TacVLA model by default, as
`tacvla serve --config tiny --random-init` would). `--attackers` connections each send
`--messages` valid requests padded to just under 8 MiB (an extra key the server drops)
and never read a reply, while one normal openpi client keeps asking. Reported: the
server's resident memory fresh, at its peak during the attack and after the attackers
left, and the normal client's latency before and during the attack. Before the bounds
(issue #11): 361 -> 1,957 MiB, never returned, and 17.8 s for the normal client.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import platform
import statistics
import threading
import time
from pathlib import Path
from typing import Any, Literal

import tyro
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from tacvla.provenance import write_result_json
from tacvla.serve.protocol import pack


@dataclasses.dataclass(frozen=True)
class Args:
    policy: Literal["echo", "tiny"] = "tiny"
    attackers: int = 12
    messages: int = 16
    """requests each attacker sends without reading"""
    message_mib: float = 7.99
    seconds: float = 10.0
    """how long the normal client measures, before and during the attack"""
    settle_s: float = 5.0
    """wait after the attackers left, before reading the server's memory again"""
    json: Path | None = None
    note: str = ""


def _make_policy(name: str) -> Any:
    if name == "echo":
        from tacvla.serve.testing import EchoPolicy

        return EchoPolicy(delay_s=0.02)
    from tacvla.model.inference import random_policy

    return random_policy("tiny", 8, 7, prompt="Disassemble the object from the shaft.")


def _serve_child(name: str, ready: Any, stop: Any) -> None:
    from tacvla.serve.server import BackgroundServer, PolicyServer

    background = BackgroundServer(PolicyServer(_make_policy(name), port=0))
    background.start()
    ready.put(background.url)
    stop.wait()
    background.stop()


def _rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def _latencies(client: WebsocketClientPolicy, observation: dict, seconds: float) -> list[float]:
    samples, until = [], time.perf_counter() + seconds
    while time.perf_counter() < until:
        start = time.perf_counter()
        client.infer(observation)
        samples.append((time.perf_counter() - start) * 1e3)
    return sorted(samples)


def _summary(samples: list[float]) -> dict[str, float]:
    return {
        "requests": len(samples),
        "median_ms": statistics.median(samples),
        "p99_ms": samples[int(0.99 * (len(samples) - 1))],
    }


def _attack(url: str, payload: bytes, messages: int, stop: threading.Event) -> None:
    ws = connect(url, max_size=None)
    ws.socket.settimeout(1.0)  # a send blocked by backpressure gives up at the end
    try:
        for _ in range(messages):
            if stop.is_set():
                break
            try:
                ws.send(payload)
            except TimeoutError:
                continue
            except ConnectionClosed:
                break
        stop.wait()
    finally:
        ws.socket.close()


def main(args: Args) -> dict[str, Any]:
    context = multiprocessing.get_context("spawn")
    ready, stop_server = context.Queue(), context.Event()
    child = context.Process(target=_serve_child, args=(args.policy, ready, stop_server))
    child.start()
    try:
        url = ready.get(timeout=120)
        client = WebsocketClientPolicy(url)
        spec = client.get_server_metadata()["observation_spec"]
        import numpy as np

        observation = {k: np.zeros(e["shape"], e["dtype"]) for k, e in spec.items()}
        _latencies(client, observation, 2.0)  # warm-up
        fresh = _rss_mib(child.pid)
        quiet = _latencies(client, observation, args.seconds)
        padding = int(args.message_mib * 2**20) - len(pack(observation)) - 64
        payload = pack({**observation, "padding": b"\0" * padding})
        stop_attack = threading.Event()
        attackers = [
            threading.Thread(target=_attack, args=(url, payload, args.messages, stop_attack))
            for _ in range(args.attackers)
        ]
        for thread in attackers:
            thread.start()
        peak = [fresh]

        def watch() -> None:
            while not stop_attack.is_set():
                peak.append(_rss_mib(child.pid))
                time.sleep(0.1)

        watcher = threading.Thread(target=watch)
        watcher.start()
        during = _latencies(client, observation, args.seconds)
        stop_attack.set()
        for thread in [*attackers, watcher]:
            thread.join()
        time.sleep(args.settle_s)  # the server notices the closed sockets and trims
        after = _rss_mib(child.pid)
        after_client = _latencies(client, observation, 2.0)
        client._ws.close()
    finally:
        stop_server.set()
        child.join(30)
    result = {
        "policy": args.policy,
        "attackers": args.attackers,
        "messages_each": args.messages,
        "message_bytes": len(payload),
        "rss_mib": {"fresh": fresh, "peak_during_attack": max(peak), "after_attack": after},
        "normal_client": {
            "before_attack": _summary(quiet),
            "during_attack": _summary(during),
            "after_attack": _summary(after_client),
        },
        "machine": platform.platform(),
        "note": args.note,
    }
    print(f"server RSS MiB: fresh {fresh:.0f}, peak {max(peak):.0f}, after {after:.0f}")
    for name, row in result["normal_client"].items():
        print(f"normal client {name:14}: {row}")
    if args.json is not None:
        write_result_json(args.json, result)
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
