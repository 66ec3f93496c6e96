"""Requests built to cost the server: a 7 MiB prompt, a map with a million keys, deep
nesting. They are refused from their msgpack headers, before anything is decoded, and the
error text names where and the sizes instead of echoing them."""

from __future__ import annotations

import numpy as np
import pytest
from websockets.sync.client import connect

from tacvla import keys
from tacvla.serve.protocol import MAX_ERROR_CHARS, MAX_PROMPT_CHARS, pack, unpack
from tacvla.serve.server import serve_in_background
from tacvla.serve.testing import EchoPolicy

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def served():
    policy = EchoPolicy(action_horizon=4, state_dim=2, action_dim=3, image_shape=(8, 8, 3))
    with serve_in_background(policy, max_message_bytes=16 * 2**20) as background:
        yield policy, background


def _ask(url: str, message: dict) -> str | bytes:
    with connect(url, max_size=None) as ws:
        unpack(ws.recv())  # metadata
        ws.send(pack(message))
        return ws.recv()


def test_huge_prompt_is_refused_before_inference_and_not_echoed(served):
    policy, background = served
    observation = {**policy.fake_observation(), keys.PROMPT: "x" * (7 * 2**20)}
    reply = _ask(background.url, observation)
    assert isinstance(reply, str) and reply.startswith("ObservationError:")
    assert f"observation['prompt']: a string of {7 * 2**20 + 0} bytes" in reply
    assert f"at most {MAX_PROMPT_CHARS} characters" in reply
    assert len(reply) <= MAX_ERROR_CHARS and policy.calls == 0
    assert background.server.stats.structure_refusals == 1


def test_million_key_map_gets_a_short_error(served):
    _, background = served
    flood = {f"k{i}": 0 for i in range(1_000_000)}
    reply = _ask(background.url, flood)
    assert reply == "ObservationError: observation: a map of 1000000 keys; at most 64 accepted"
    assert background.server.stats.structure_refusals == 1


def test_deep_nesting_and_many_elements_are_refused_from_the_headers(served):
    policy, background = served
    nested: object = 1
    for _ in range(100):
        nested = [nested]
    replies = [
        _ask(background.url, {**policy.fake_observation(), "extra": nested}),
        _ask(background.url, {f"k{i}": list(range(64)) for i in range(64)}),
    ]
    assert "observation['extra']: nested deeper than 8 levels" in replies[0]
    assert "more than 4096 objects" in replies[1]
    assert all(len(reply) <= MAX_ERROR_CHARS for reply in replies) and policy.calls == 0


def test_a_normal_request_still_works_after_the_attacks(served):
    policy, background = served
    reply = unpack(_ask(background.url, policy.fake_observation(marker=0.5)))
    assert np.isfinite(reply["actions"]).all()
