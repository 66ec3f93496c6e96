import http.client
import logging
import threading
import time

import numpy as np
import pytest
import websockets.exceptions
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from websockets.sync.client import connect

from tacvla import keys
from tacvla.serve.protocol import pack, unpack
from tacvla.serve.server import PolicyServer, ServeArgs, main, serve_in_background
from tacvla.serve.testing import EchoPolicy

pytestmark = pytest.mark.timeout(60)


def _wait_until(condition, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.01)
    return condition()


def test_openpi_client_round_trip(server, policy):
    client = WebsocketClientPolicy(server.url)
    metadata = client.get_server_metadata()
    assert metadata["action_horizon"] == 6 and metadata["action_dim"] == 3
    assert metadata["observation_spec"][keys.TACTILE] == {"shape": [15, 8], "dtype": "float32"}

    # a client can build a valid request from the metadata alone
    request = {
        key: np.zeros(entry["shape"], entry["dtype"])
        for key, entry in metadata["observation_spec"].items()
    }
    request[keys.STATE][0] = 7.0
    request[keys.TACTILE][:2, :2] = 50.0
    reply = client.infer(request)
    assert reply["actions"].dtype == np.float32 and reply["actions"].shape == (6, 3)
    np.testing.assert_array_equal(reply["actions"][:, 0], 7.0 + np.arange(6))
    assert reply["contact"] is True and reply["tactile_activity"] == 4.0
    assert 0 <= reply["server_timing"]["infer_ms"] <= reply["server_timing"]["total_ms"]
    client._ws.close()


def test_healthz_answers_200_without_a_key(policy):
    with serve_in_background(policy, api_key="secret") as server:
        connection = http.client.HTTPConnection("127.0.0.1", server.server.port, timeout=5)
        connection.request("GET", "/healthz")
        assert connection.getresponse().status == 200


def test_api_key_is_required_and_checked(policy):
    with serve_in_background(policy, api_key="secret") as server:
        for key in (None, "wrong", "secret-but-longer"):
            with pytest.raises(websockets.exceptions.InvalidStatus) as exc:
                WebsocketClientPolicy(server.url, api_key=key)
            assert exc.value.response.status_code == 401
        client = WebsocketClientPolicy(server.url, api_key="secret")
        assert client.infer(policy.fake_observation(2.0))["actions"][0, 0] == 2.0
        client._ws.close()


def test_bad_requests_get_a_clear_error_and_the_connection_stays_usable(server, policy):
    client = WebsocketClientPolicy(server.url)
    bad = policy.fake_observation() | {keys.STATE: np.zeros(5, np.float32)}
    with pytest.raises(
        RuntimeError, match=r"ObservationError: 'observation.state'.*\[4\], got \[5\]"
    ):
        client.infer(bad)
    client._ws.send(b"\x93\x01")  # truncated msgpack
    assert client._ws.recv().startswith("ObservationError: not a valid msgpack")
    client._ws.send("a text frame")
    assert "binary" in client._ws.recv()
    assert client.infer(policy.fake_observation(3.0))["actions"][0, 0] == 3.0
    client._ws.close()


def test_policy_failures_are_reported_and_survived(policy):
    class FailingOnMarker(EchoPolicy):
        def infer(self, observation):
            if observation[keys.STATE][0] == 13:
                raise RuntimeError("boom")
            if observation[keys.STATE][0] == 14:
                raise ValueError("state out of range")
            return super().infer(observation)

    failing = FailingOnMarker(state_dim=4, image_shape=(8, 8, 3))
    with serve_in_background(failing) as server:
        client = WebsocketClientPolicy(server.url)
        with pytest.raises(RuntimeError, match=r"InternalError: RuntimeError: boom"):
            client.infer(failing.fake_observation(13.0))
        with pytest.raises(RuntimeError, match=r"ObservationError: state out of range"):
            client.infer(failing.fake_observation(14.0))
        assert client.infer(failing.fake_observation(1.0))["actions"][0, 0] == 1.0
        client._ws.close()


def test_a_policy_breaking_its_metadata_is_an_internal_error():
    class WrongDim(EchoPolicy):
        def infer(self, observation):
            return super().infer(observation) | {"actions": np.zeros((6, 2), np.float32)}

    wrong = WrongDim(state_dim=4, action_dim=3, image_shape=(8, 8, 3))
    with serve_in_background(wrong) as server:
        client = WebsocketClientPolicy(server.url)
        with pytest.raises(RuntimeError, match=r"InternalError: .*shape \[6, 2\].*\(H, 3\)"):
            client.infer(wrong.fake_observation())
        client._ws.close()


def test_oversized_message_closes_only_that_connection(server, policy):
    with connect(server.url, max_size=None) as raw:
        unpack(raw.recv())  # metadata
        raw.send(b"\0" * (2**20 + 1))
        with pytest.raises(websockets.exceptions.ConnectionClosed) as exc:
            raw.recv()
        assert exc.value.rcvd is not None and exc.value.rcvd.code == 1009
    client = WebsocketClientPolicy(server.url)
    assert client.infer(policy.fake_observation(5.0))["actions"][0, 0] == 5.0
    client._ws.close()


def test_client_vanishing_mid_request_harms_nobody(caplog):
    slow = EchoPolicy(state_dim=4, image_shape=(8, 8, 3), delay_s=0.2)
    with caplog.at_level(logging.INFO), serve_in_background(slow) as server:
        raw = connect(server.url)
        raw.recv()
        raw.send(pack(slow.fake_observation(1.0)))
        raw.socket.close()  # abrupt: no closing handshake while the policy still runs
        client = WebsocketClientPolicy(server.url)
        assert client.infer(slow.fake_observation(2.0))["actions"][0, 0] == 2.0
        assert slow.calls == 2  # the orphaned request ran; its reply went nowhere
        client._ws.close()
        assert _wait_until(lambda: server.server.connection_count == 0)
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


def _hammer(url, policy, clients, requests):
    """`clients` threads x `requests` each; every reply must echo its own marker."""
    errors: list[str] = []

    def run(client_id: int) -> None:
        client = WebsocketClientPolicy(url)
        try:
            for i in range(requests):
                marker = float(client_id * 10_000 + i)
                actions = client.infer(policy.fake_observation(marker))["actions"]
                if actions[0, 0] != marker or actions[-1, 0] != marker + len(actions) - 1:
                    errors.append(f"client {client_id} request {i} got {actions[0, 0]}")
        except Exception as exc:
            errors.append(f"client {client_id}: {exc!r}")
        finally:
            client._ws.close()

    threads = [threading.Thread(target=run, args=(c,)) for c in range(clients)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(120)
    assert not any(thread.is_alive() for thread in threads)
    return errors


def _check_concurrent_clients(server, policy, requests):
    calls_before = policy.calls
    assert not _hammer(server.url, policy, clients=8, requests=5)  # warm-up
    threads_before = threading.active_count()
    assert not _hammer(server.url, policy, clients=8, requests=requests)
    assert policy.calls - calls_before == 8 * (5 + requests)
    assert _wait_until(lambda: server.server.connection_count == 0)
    assert _wait_until(lambda: threading.active_count() <= threads_before)


def test_concurrent_clients_get_their_own_replies(server, policy):
    _check_concurrent_clients(server, policy, requests=200)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_concurrent_clients_full_load_without_leaks(server, policy):
    import tracemalloc

    tracemalloc.start()
    _check_concurrent_clients(server, policy, requests=20)
    before = tracemalloc.get_traced_memory()[0]
    _check_concurrent_clients(server, policy, requests=200)
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert grown < 5 * 2**20, f"traced memory grew by {grown / 2**20:.1f} MiB"


def test_metadata_must_describe_the_observation():
    class NoSpec(EchoPolicy):
        @property
        def metadata(self):
            return {"action_horizon": 1, "action_dim": 1, "prompt": ""}

    with pytest.raises(ValueError, match="observation_spec"):
        PolicyServer(NoSpec())


def test_a_port_in_use_is_reported(server, policy):
    with (
        pytest.raises(RuntimeError, match="failed to start"),
        serve_in_background(policy, port=server.server.port),
    ):
        pass


def test_cli_without_a_policy_source_explains_itself():
    with pytest.raises(SystemExit, match="--checkpoint"):
        main([])


# --- hostile handshakes (issue 11) --------------------------------------------------------


def _handshake(port: int, *headers: str) -> bytes:
    import socket

    request = (
        "GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
        + "".join(f"{h}\r\n" for h in headers)
        + "\r\n"
    )
    with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
        sock.sendall(request.encode())
        return sock.recv(4096)


def test_two_authorization_headers_are_refused_not_a_500(policy, caplog):
    with serve_in_background(policy, api_key="k3y") as background:
        port = background.server.port
        reply = _handshake(port, "Authorization: Api-Key k3y", "Authorization: Api-Key k3y")
        assert reply.startswith(b"HTTP/1.1 400")
        assert _handshake(port, "Authorization: Api-Key k3y").startswith(b"HTTP/1.1 101")
        assert _handshake(port, "Authorization: Api-Key \xff").startswith(b"HTTP/1.1 401")
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


def test_refused_handshakes_are_logged_once_per_interval(policy, caplog):
    with (
        caplog.at_level(logging.WARNING, logger="tacvla.serve.server"),
        serve_in_background(policy, api_key="k3y", max_failed_handshakes=0) as background,
    ):
        for _ in range(50):
            reply = _handshake(background.server.port, "Authorization: x")
            assert reply.startswith(b"HTTP/1.1 401")
    refusals = [r for r in caplog.records if "refused" in r.getMessage()]
    assert len(refusals) == 1


def test_an_address_with_many_failed_handshakes_is_throttled(policy):
    with serve_in_background(policy, api_key="k3y", max_failed_handshakes=5) as background:
        port = background.server.port
        for _ in range(5):
            assert _handshake(port, "Authorization: Api-Key guess").startswith(b"HTTP/1.1 401")
        # The limit is reached: even the right key is refused (a guesser learns nothing)
        # without the key being compared, until the window is over.
        assert _handshake(port, "Authorization: Api-Key k3y").startswith(b"HTTP/1.1 429")
        assert _handshake(port, "Authorization: Api-Key guess").startswith(b"HTTP/1.1 429")
        assert background.server.stats.throttled_handshakes == 2
        # Health checks are never throttled.
        connection = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
        connection.request("GET", "/healthz")
        assert connection.getresponse().status == 200


def test_api_key_file_and_environment(tmp_path, monkeypatch):
    from tacvla.serve.protocol import resolve_api_key

    (tmp_path / "key").write_text("s3cret\n")
    monkeypatch.setenv("TACVLA_API_KEY", "from-env")
    assert resolve_api_key(None, tmp_path / "key") == "s3cret"
    assert resolve_api_key("given", tmp_path / "key") == "given"
    assert resolve_api_key(None, None) == "from-env"
    (tmp_path / "empty").write_text("")
    with pytest.raises(ValueError, match="holds no key"):
        resolve_api_key(None, tmp_path / "empty")


def test_the_server_binds_loopback_by_default(policy):
    # README: `tacvla serve` binds 127.0.0.1 unless --host says otherwise.
    assert ServeArgs().host == "127.0.0.1"
    with serve_in_background(policy) as background:
        sockets = background.server._server.sockets
        assert {sock.getsockname()[0] for sock in sockets} == {"127.0.0.1"}
