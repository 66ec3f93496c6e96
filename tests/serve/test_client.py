import numpy as np
import pytest

from tacvla import keys
from tacvla.serve.broker import ActionChunkBroker
from tacvla.serve.client import RemotePolicy, parse_url
from tacvla.serve.server import serve_in_background

pytestmark = pytest.mark.timeout(60)


def test_parse_url():
    assert parse_url("ws://127.0.0.1:8000") == "ws://127.0.0.1:8000"
    assert parse_url("localhost:9") == "ws://localhost:9"
    for bad in ("http://127.0.0.1:8000", "ws://127.0.0.1", "ws://:80"):
        with pytest.raises(ValueError, match="URL like ws://"):
            parse_url(bad)


def test_remote_policy_matches_in_process_policy(server, policy):
    with RemotePolicy(server.url) as remote:
        assert remote.metadata["observation_spec"] == policy.metadata["observation_spec"]
        observation = policy.fake_observation(4.0, pressed=True)
        local, far = policy.infer(observation), remote.infer(observation)
        np.testing.assert_array_equal(far["actions"], local["actions"])
        assert far["contact"] is local["contact"] is True
        assert far["tactile_activity"] == local["tactile_activity"]

        broker = ActionChunkBroker(remote, execute_steps=2)
        actions = [broker.step(policy.fake_observation(10.0))["action"][0] for _ in range(3)]
        assert actions == [10.0, 11.0, 10.0]


def test_remote_policy_raises_value_error_for_bad_observations(server, policy):
    with RemotePolicy(server.url) as remote:
        observation = policy.fake_observation() | {keys.TACTILE: np.zeros((8, 15), np.float32)}
        with pytest.raises(ValueError, match=r"'observation.tactile'.*\[15, 8\], got \[8, 15\]"):
            remote.infer(observation)
        assert remote.infer(policy.fake_observation(1.0))["actions"][0, 0] == 1.0


def test_tiny_policy_served_end_to_end():
    from tacvla.model.inference import random_policy

    tiny = random_policy("tiny", 8, 7, prompt="Slide the object inward and pull it out.")
    spec = tiny.metadata["observation_spec"]
    observation = {key: np.zeros(e["shape"], e["dtype"]) for key, e in spec.items()}
    with serve_in_background(tiny) as server, RemotePolicy(server.url) as remote:
        reply = remote.infer(observation)
    horizon, action_dim = tiny.metadata["action_horizon"], tiny.metadata["action_dim"]
    assert reply["actions"].shape == (horizon, action_dim) == (horizon, 7)
    assert np.isfinite(reply["actions"]).all()
    assert reply["contact"] is False  # an all-zero pad is no contact


def test_graded_gate_weight_reaches_the_robot():
    from tacvla.model.inference import random_policy

    graded = random_policy("tiny", 8, 7, prompt="Press the clip.", tactile_mode="graded")
    spec = graded.metadata["observation_spec"]
    observation = {key: np.zeros(e["shape"], e["dtype"]) for key, e in spec.items()}
    observation[keys.TACTILE] = np.full(keys.TACTILE_SHAPE, 120.0, np.float32)  # firm touch
    local = graded.infer(observation)
    with serve_in_background(graded) as server, RemotePolicy(server.url) as remote:
        reply = remote.infer(observation)
    assert reply["contact"] is True and 0.0 < reply["gate"] <= 1.0
    assert reply["gate"] == pytest.approx(local["gate"])  # the gate is deterministic; noise isn't


@pytest.mark.timeout(120)
def test_tacvla_serve_command_with_api_key(tmp_path):
    import os
    import socket
    import subprocess
    import sys
    import time
    import urllib.request

    with socket.socket() as probe:  # a free loopback port for the child process
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    serve = ["serve", "--config", "tiny", "--random-init", "--port", str(port), "--prompt", "Go."]
    command = [sys.executable, "-m", "tacvla.cli", *serve]
    env = os.environ | {"TACVLA_API_KEY": "k3y"}
    child = subprocess.Popen(command, env=env, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1) as r:
                    assert r.status == 200
                    break
            except OSError:
                assert child.poll() is None, child.stderr.read()
                time.sleep(0.5)
        with RemotePolicy(f"ws://127.0.0.1:{port}", api_key="k3y") as remote:
            spec = remote.metadata["observation_spec"]
            observation = {key: np.zeros(e["shape"], e["dtype"]) for key, e in spec.items()}
            assert remote.metadata["prompt"] == "Go."
            assert remote.infer(observation)["actions"].shape[1] == 7
    finally:
        child.terminate()
        child.wait(10)
