from collections.abc import Iterator

import pytest

from tacvla.serve.server import BackgroundServer, serve_in_background
from tacvla.serve.testing import EchoPolicy


@pytest.fixture
def policy() -> EchoPolicy:
    return EchoPolicy(action_horizon=6, state_dim=4, action_dim=3, image_shape=(8, 8, 3))


@pytest.fixture
def server(policy: EchoPolicy) -> Iterator[BackgroundServer]:
    with serve_in_background(policy, max_message_bytes=2**20) as background:
        yield background
