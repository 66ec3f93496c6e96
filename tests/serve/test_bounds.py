"""What one client may hold: one request in flight, a share of the queued-bytes budget, its
turn at the inference thread; and micro-batching that keeps every reply its own.

A `GatedEchoPolicy` blocks inside the policy call until the test releases it, so every
ordering below is forced by the test, not by timing.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pytest
from websockets.sync.client import ClientConnection, connect

from tacvla import keys
from tacvla.serve.protocol import SERVER_BUSY, pack, unpack
from tacvla.serve.server import serve_in_background
from tacvla.serve.testing import EchoPolicy

pytestmark = pytest.mark.timeout(60)


class GatedEchoPolicy(EchoPolicy):
    """EchoPolicy whose calls wait for `release`; `order` lists the markers served."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(action_horizon=4, state_dim=2, action_dim=3, **kwargs)
        self.release = threading.Event()
        self.entered = threading.Semaphore(0)
        self.order: list[float] = []

    def infer_batch(self, observations: Sequence[Mapping[str, Any]]) -> list[Any]:
        self.order.extend(float(o[keys.STATE][0]) for o in observations)
        self.entered.release()
        assert self.release.wait(30), "the test never released the policy"
        return super().infer_batch(observations)


def _wait_until(condition, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.005)
    return condition()


def _client(url: str) -> ClientConnection:
    ws = connect(url, max_size=None)
    unpack(ws.recv())  # metadata
    return ws


def _marker(reply: str | bytes) -> float:
    assert isinstance(reply, bytes), reply
    return float(unpack(reply)["actions"][0, 0])


def test_a_connection_is_not_read_while_its_request_is_in_flight():
    policy = GatedEchoPolicy(image_shape=(8, 8, 3))
    with serve_in_background(policy) as background, _client(background.url) as ws:
        for marker in (1.0, 2.0, 3.0):
            ws.send(pack(policy.fake_observation(marker)))
        assert policy.entered.acquire(timeout=10)  # request 1 is in the policy
        # Nothing behind request 1 is read, not even a ping: without backpressure the
        # server's library reads ahead (16 messages by default) and answers the ping.
        assert not ws.ping().wait(1.0)
        assert background.server.stats.requests == 1
        policy.release.set()
        assert [_marker(ws.recv(timeout=10)) for _ in range(3)] == [1.0, 2.0, 3.0]
        assert background.server.stats.requests == 3


def test_queued_bytes_are_bounded_and_returned():
    policy = GatedEchoPolicy(image_shape=(32, 32, 3))
    size = len(pack(policy.fake_observation(0.0)))
    budget = int(2.5 * size)  # room for two requests
    with serve_in_background(
        policy, max_message_bytes=budget, max_queued_bytes=budget
    ) as background:
        stats = background.server.stats
        first, second, third = (_client(background.url) for _ in range(3))
        first.send(pack(policy.fake_observation(1.0)))
        assert policy.entered.acquire(timeout=10)
        second.send(pack(policy.fake_observation(2.0)))
        assert _wait_until(lambda: stats.queued_bytes == 2 * size)
        third.send(pack(policy.fake_observation(3.0)))  # over budget: refused, not decoded
        refusal = third.recv(timeout=10)
        assert isinstance(refusal, str) and refusal.startswith(f"{SERVER_BUSY}:")
        assert f"hold {2 * size} of {budget} bytes" in refusal
        policy.release.set()
        assert _marker(first.recv(timeout=10)) == 1.0
        assert _marker(second.recv(timeout=10)) == 2.0
        third.send(pack(policy.fake_observation(3.0)))  # room again
        assert _marker(third.recv(timeout=10)) == 3.0
        for ws in (first, second, third):
            ws.close()
        assert _wait_until(lambda: background.server.connection_count == 0)
        assert stats.busy_refusals == 1 and stats.peak_queued_bytes == 2 * size
        assert stats.queued_bytes == 0 and policy.order == [1.0, 2.0, 3.0]
        if sys.platform.startswith("linux"):  # freed memory handed back as clients leave
            assert _wait_until(lambda: stats.memory_releases >= 1)


def test_a_busy_client_cannot_starve_another():
    policy = GatedEchoPolicy(image_shape=(8, 8, 3))
    with (
        serve_in_background(policy) as background,
        _client(background.url) as flood,
        _client(background.url) as other,
    ):
        for marker in (1.0, 2.0, 3.0, 4.0):  # the flood sends all it has at once
            flood.send(pack(policy.fake_observation(marker)))
        assert policy.entered.acquire(timeout=10)
        other.send(pack(policy.fake_observation(10.0)))
        assert _wait_until(lambda: background.server.scheduler.waiting == 1)
        policy.release.set()
        assert _marker(other.recv(timeout=10)) == 10.0
        assert [_marker(flood.recv(timeout=10)) for _ in range(4)] == [1.0, 2.0, 3.0, 4.0]
        # The other client's request ran second, not after the flood's four.
        assert policy.order == [1.0, 10.0, 2.0, 3.0, 4.0]


def test_waiting_requests_run_as_one_batch_and_each_gets_its_own_reply():
    policy = GatedEchoPolicy(image_shape=(8, 8, 3))
    with serve_in_background(policy, max_batch=8, batch_window_ms=0) as background:
        clients = [_client(background.url) for _ in range(4)]
        clients[0].send(pack(policy.fake_observation(0.0)))
        assert policy.entered.acquire(timeout=10)  # request 0 runs alone
        for marker, ws in enumerate(clients[1:], start=1):
            ws.send(pack(policy.fake_observation(float(marker))))
        assert _wait_until(lambda: background.server.scheduler.waiting == 3)
        policy.release.set()
        replies = [unpack(ws.recv(timeout=10)) for ws in clients]
        for marker, reply in enumerate(replies):
            np.testing.assert_array_equal(reply["actions"][:, 0], marker + np.arange(4))
        assert [reply["server_timing"]["batch_size"] for reply in replies] == [1, 3, 3, 3]
        assert policy.batch_sizes == [1, 3]
        for ws in clients:
            ws.close()


def test_a_bad_request_in_a_batch_fails_alone():
    policy = GatedEchoPolicy(image_shape=(8, 8, 3))
    requests = [policy.fake_observation(marker) for marker in (0.0, 1.0, 2.0)]
    # The spec accepts any number of tactile rows (-1); the policy itself refuses 14.
    policy.metadata["observation_spec"][keys.TACTILE]["shape"] = [-1, 8]
    requests[2][keys.TACTILE] = np.zeros((14, 8), np.float32)
    with serve_in_background(policy, max_batch=8, batch_window_ms=0) as background:
        clients = [_client(background.url) for _ in range(3)]
        clients[0].send(pack(requests[0]))
        assert policy.entered.acquire(timeout=10)
        clients[1].send(pack(requests[1]))
        clients[2].send(pack(requests[2]))
        assert _wait_until(lambda: background.server.scheduler.waiting == 2)
        policy.release.set()
        assert _marker(clients[0].recv(timeout=10)) == 0.0
        assert _marker(clients[1].recv(timeout=10)) == 1.0
        error = clients[2].recv(timeout=10)
        assert isinstance(error, str) and error.startswith("ObservationError:")
        for ws in clients:
            ws.close()


def test_a_lone_client_never_waits_for_a_batch_to_fill():
    # A window longer than the test's timeout: waiting for company would fail the test.
    policy = EchoPolicy(action_horizon=4, state_dim=2, action_dim=3, image_shape=(8, 8, 3))
    with (
        serve_in_background(policy, max_batch=8, batch_window_ms=600_000) as background,
        _client(background.url) as ws,
    ):
        for marker in (1.0, 2.0, 3.0):
            ws.send(pack(policy.fake_observation(marker)))
            assert _marker(ws.recv(timeout=30)) == marker
    assert policy.batch_sizes == [1, 1, 1]
