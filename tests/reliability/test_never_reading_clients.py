"""Connections that send and never read, against a live server in its own process: its
memory stays within the queued-bytes budget and a normal client is still answered (issue
11, section 2; before the bounds, 12 such connections took a server from 361 to 1,957 MiB
and a normal client waited 17.8 s). `benchmarks/serve_attack.py` measures the same at full
size; this is the bounded, loopback-only version for the test run."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from tacvla.serve.protocol import SERVER_BUSY, pack, unpack
from tacvla.serve.testing import EchoPolicy

pytestmark = [
    pytest.mark.timeout(60),
    pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads RSS from /proc"),
]

MESSAGE_MIB, QUEUED_MIB = 2, 8
ATTACKERS, MESSAGES = 6, 16  # 192 MiB sent, never read: websockets alone reads ahead 16
# messages per connection. With backpressure a connection holds one request in flight and
# one being received, each about twice (the frame and its decoded copy).
BOUND_MIB = 2 * 2 * ATTACKERS * MESSAGE_MIB + 8

# The server's own process: an echo policy, small bounds; stops when stdin closes.
SERVER = f"""
import sys
from tacvla.serve.server import serve_in_background
from tacvla.serve.testing import EchoPolicy
policy = EchoPolicy(action_horizon=4, state_dim=2, action_dim=3, image_shape=(8, 8, 3))
with serve_in_background(
    policy, max_message_bytes={MESSAGE_MIB + 1} * 2**20, max_queued_bytes={QUEUED_MIB} * 2**20
) as background:
    print(background.url, flush=True)
    sys.stdin.read()
"""


def _rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def _attack(url: str, payload: bytes, stop: threading.Event) -> None:
    # No keepalive: an attacker's connection outlives its test (its receiving thread stays
    # blocked after the raw close below), and keepalive pings draw from the global `random`
    # while later tests run, which hypothesis reports as a HypothesisDeprecationWarning.
    ws = connect(url, max_size=None, ping_interval=None)
    ws.socket.settimeout(0.5)  # a send held by backpressure gives up instead of blocking
    try:
        for _ in range(MESSAGES):
            try:
                ws.send(payload)
            except TimeoutError:
                break
            except ConnectionClosed:
                break
        stop.wait()
    finally:
        ws.socket.close()


def _ask_until_answered(ws, request: bytes) -> bytes:
    """Send until answered: while the budget is full a request is refused as busy (the
    client may retry), never queued without bound."""
    while True:
        ws.send(request)
        reply = ws.recv(timeout=10)
        if isinstance(reply, bytes):
            return reply
        assert reply.startswith(f"{SERVER_BUSY}:"), reply
        time.sleep(0.01)


def test_never_reading_clients_stay_within_the_memory_budget():
    server = subprocess.Popen(
        [sys.executable, "-c", SERVER], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    stop = threading.Event()
    attackers: list[threading.Thread] = []
    try:
        assert server.stdout is not None
        url = server.stdout.readline().strip()
        assert url.startswith("ws://127.0.0.1:"), url
        policy = EchoPolicy(action_horizon=4, state_dim=2, action_dim=3, image_shape=(8, 8, 3))
        with connect(url, max_size=None) as normal:
            unpack(normal.recv())  # metadata
            normal.send(pack(policy.fake_observation(0.5)))
            unpack(normal.recv(timeout=10))  # warm: the server's buffers exist
            fresh = _rss_mib(server.pid)

            observation = policy.fake_observation(1.0)
            padding = MESSAGE_MIB * 2**20 - len(pack(observation)) - 64
            payload = pack({**observation, "padding": b"\0" * padding})
            attackers = [
                threading.Thread(target=_attack, args=(url, payload, stop))
                for _ in range(ATTACKERS)
            ]
            for thread in attackers:
                thread.start()
            peak, latencies = fresh, []
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:
                start = time.monotonic()
                reply = _ask_until_answered(normal, pack(policy.fake_observation(0.5)))
                latencies.append(time.monotonic() - start)
                assert np.allclose(unpack(reply)["actions"][0, 0], 0.5)
                peak = max(peak, _rss_mib(server.pid))
                time.sleep(0.02)
    finally:
        stop.set()
        for thread in attackers:
            thread.join(10)
        server.communicate(timeout=20)  # closes stdin: the server stops
    assert peak - fresh < BOUND_MIB, (fresh, peak)  # measured: about 35 MiB
    assert max(latencies) < 2.0, max(latencies)
