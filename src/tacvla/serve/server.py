"""`tacvla serve`: one loaded `ChunkPolicy` behind the openpi WebSocket protocol.

The unmodified `openpi_client.websocket_client_policy.WebsocketClientPolicy` connects:

1. handshake. `GET /healthz` answers 200 without a key. With an API key configured, a
   client must send `Authorization: Api-Key <key>` (what openpi-client sends) or is
   refused with HTTP 401 (constant-time comparison).
2. the server sends one msgpack frame: the policy's metadata (`action_horizon`,
   `action_dim`, `prompt`, `observation_spec`), enough to build a valid request.
3. per request: the client sends an observation map (msgpack-numpy); the server replies
   `{"actions": (H, A) float32, "contact": bool, "tactile_activity": float,
   "server_timing": {"infer_ms", "total_ms"}}`.

Errors, a deliberate difference from openpi: openpi's server sends a traceback as a text
frame and closes. We send a text frame too (openpi-client turns any text frame into a
`RuntimeError` carrying it), prefixed `ObservationError:` for a bad request,
`ModelOutputError:` when the model produced NaN or inf actions (the checkpoint is at fault,
not the request) or `InternalError:` for another policy failure, and keep the connection
open: the client may fix its observation and send again. Messages above
`max_message_bytes` close that connection (WebSocket code 1009). Other clients never notice
any of this.

Concurrency: every connection shares one policy; inference runs in a single worker thread,
so requests are serialized (one model, one accelerator: batching would only pay off with
many robots and costs latency to the single-robot case) while the event loop keeps
answering handshakes, health checks and other clients' I/O.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import hmac
import logging
import math
import threading
import time
import traceback
from collections.abc import Iterator, Mapping
from contextlib import contextmanager, suppress
from http import HTTPStatus
from pathlib import Path
from typing import Any, Literal

import numpy as np
import tyro
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from tacvla.contact_rule import PAD_RULES, check_pad_rule, metadata_rule
from tacvla.interface import ChunkPolicy, NonFiniteActionError, check_finite_actions
from tacvla.serve.protocol import (
    INTERNAL_ERROR,
    MAX_ERROR_CHARS,
    MODEL_OUTPUT_ERROR,
    OBSERVATION_ERROR,
    ProtocolError,
    pack,
    resolve_api_key,
    unpack,
    validate_observation,
)

log = logging.getLogger(__name__)

REQUIRED_METADATA = ("action_horizon", "action_dim", "prompt", "observation_spec")
REFUSAL_LOG_INTERVAL_S = 60.0  # refused handshakes: one line, then a count per interval


class PolicyServer:
    """Serves one `ChunkPolicy` to any number of openpi clients.

    Args:
        policy: the loaded policy, shared by every connection.
        host: interface to bind; loopback unless you mean to expose it.
        port: TCP port; 0 picks a free one (see `port` once serving).
        api_key: if set, clients must send `Authorization: Api-Key <api_key>`.
        max_message_bytes: largest request accepted; bigger ones close the connection.
    """

    def __init__(
        self,
        policy: ChunkPolicy,
        *,
        host: str = "127.0.0.1",
        port: int = 8000,
        api_key: str | None = None,
        max_message_bytes: int = 8 * 2**20,
    ) -> None:
        metadata = dict(policy.metadata)
        missing = [name for name in REQUIRED_METADATA if name not in metadata]
        if missing:
            raise ValueError(f"policy metadata lacks {missing}; it has {sorted(metadata)}")
        self._policy = policy
        self._metadata = metadata
        self._metadata_frame = pack(metadata)
        self._host, self._port = host, port
        self._api_key = api_key or None
        self._max_message_bytes = max_message_bytes
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._server: Server | None = None
        self._refusals_logged_at = -math.inf
        self._refusals_unlogged = 0

    @property
    def metadata(self) -> dict[str, Any]:
        return self._metadata

    @property
    def host(self) -> str:
        return self._host

    @property
    def port(self) -> int:
        """The bound port (the real one when constructed with port 0)."""
        if self._server is None:
            return self._port
        return self._server.sockets[0].getsockname()[1]

    @property
    def connection_count(self) -> int:
        """Open client connections right now."""
        return 0 if self._server is None else len(self._server.connections)

    async def serve_forever(self, started: threading.Event | None = None) -> None:
        """Serve until cancelled. Sets `started` once the socket is bound."""
        # One worker: inference is serialized; see the module docstring.
        self._executor = concurrent.futures.ThreadPoolExecutor(1, "tacvla-infer")
        try:
            async with serve(
                self._handle,
                self._host,
                self._port,
                process_request=self._process_request,
                max_size=self._max_message_bytes,
                compression=None,  # images compress poorly; openpi-client disables it too
            ) as server:
                self._server = server
                log.info("serving on ws://%s:%d", self._host, self.port)
                if started is not None:
                    started.set()
                await server.serve_forever()
        finally:
            self._executor.shutdown(wait=True)

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path == "/healthz":
            return connection.respond(HTTPStatus.OK, "OK\n")
        if self._api_key is not None:
            sent = request.headers.get_all("Authorization")
            if len(sent) > 1:
                self._log_refusal(connection, "several Authorization headers")
                return connection.respond(HTTPStatus.BAD_REQUEST, "send one Authorization header\n")
            # Header values arrive as surrogate-escaped str: encode them back byte for byte.
            given = sent[0].encode("utf-8", "surrogateescape") if sent else b""
            if not hmac.compare_digest(given, f"Api-Key {self._api_key}".encode()):
                self._log_refusal(connection, "missing or wrong API key")
                return connection.respond(HTTPStatus.UNAUTHORIZED, "missing or wrong API key\n")
        return None

    def _log_refusal(self, connection: ServerConnection, reason: str) -> None:
        """At most one warning per `REFUSAL_LOG_INTERVAL_S`, then how many were not logged:
        a client retrying a wrong key must not flood the log."""
        now = time.monotonic()
        if now - self._refusals_logged_at < REFUSAL_LOG_INTERVAL_S:
            self._refusals_unlogged += 1
            return
        if self._refusals_unlogged:
            log.warning(
                "refused %d more handshakes in the last %.0f s",
                self._refusals_unlogged,
                now - self._refusals_logged_at,
            )
        self._refusals_logged_at, self._refusals_unlogged = now, 0
        log.warning("refused %s: %s", connection.remote_address, reason)

    async def _handle(self, connection: ServerConnection) -> None:
        log.info("client %s connected", connection.remote_address)
        try:
            await connection.send(self._metadata_frame)
            async for message in connection:
                await connection.send(await self._reply(message))
        except ConnectionClosed:
            pass  # a client vanishing (even mid-request) concerns only itself
        log.info("client %s left", connection.remote_address)

    async def _reply(self, message: str | bytes) -> str | bytes:
        """The binary reply to one request, or an error text frame."""
        start = time.perf_counter()
        try:
            observation = validate_observation(
                unpack(message), self._metadata["observation_spec"], self._metadata["prompt"]
            )
        except ProtocolError as exc:
            return _error_text(OBSERVATION_ERROR, exc)
        assert self._executor is not None
        loop = asyncio.get_running_loop()
        try:
            result, infer_ms = await loop.run_in_executor(self._executor, self._infer, observation)
            actions = check_finite_actions(np.asarray(result["actions"], dtype=np.float32))
            if actions.ndim != 2 or actions.shape[1] != self._metadata["action_dim"]:
                raise RuntimeError(
                    f"policy returned actions of shape {list(actions.shape)}; its metadata "
                    f"promises (H, {self._metadata['action_dim']})"
                )
            reply: dict[str, Any] = {
                "actions": actions,
                "contact": bool(result["contact"]),
                "tactile_activity": float(result["tactile_activity"]),
            }
            if "gate" in result:  # the graded gate's weight on touch, for robot UIs
                reply["gate"] = float(result["gate"])
        except NonFiniteActionError as exc:  # the model's fault, not the client's
            log.error("%s", exc)
            return f"{MODEL_OUTPUT_ERROR}: {exc}"
        except ValueError as exc:  # the ChunkPolicy contract for bad input
            return _error_text(OBSERVATION_ERROR, exc)
        except Exception as exc:
            log.exception("inference failed")
            return f"{INTERNAL_ERROR}: {type(exc).__name__}: {exc}\n\n{traceback.format_exc()}"
        total_ms = (time.perf_counter() - start) * 1e3
        reply["server_timing"] = {"infer_ms": infer_ms, "total_ms": total_ms}
        return pack(reply)

    def _infer(self, observation: Mapping[str, Any]) -> tuple[Mapping[str, Any], float]:
        start = time.perf_counter()
        result = self._policy.infer(observation)
        return result, (time.perf_counter() - start) * 1e3


def _error_text(prefix: str, error: Exception) -> str:
    """`prefix: message`, cut to `MAX_ERROR_CHARS`: a message may quote a huge request."""
    text = f"{prefix}: {error}"
    if len(text) <= MAX_ERROR_CHARS:
        return text
    return f"{text[: MAX_ERROR_CHARS - 30]}... ({len(text)} characters, cut)"


class BackgroundServer:
    """A `PolicyServer` on its own thread and event loop (tests, benchmarks, `tacvla eval`).

    Use `serve_in_background`; `url` is `ws://HOST:PORT` once it is up.
    """

    def __init__(self, server: PolicyServer) -> None:
        self.server = server
        self._started = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._task: asyncio.Task[None] | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="tacvla-serve", daemon=True)

    @property
    def url(self) -> str:
        return f"ws://{self.server.host}:{self.server.port}"

    def start(self, timeout_s: float = 10.0) -> None:
        """Start serving; raises if the server failed to bind or did not come up in time."""
        self._thread.start()
        if not self._started.wait(timeout_s):
            raise RuntimeError(f"policy server did not start within {timeout_s} s")
        if self._error is not None:
            raise RuntimeError(f"policy server failed to start: {self._error}") from self._error

    def stop(self, timeout_s: float = 10.0) -> None:
        if self._loop is not None and self._task is not None:
            self._loop.call_soon_threadsafe(self._task.cancel)
        self._thread.join(timeout_s)

    def _run(self) -> None:
        async def main() -> None:
            self._loop = asyncio.get_running_loop()
            self._task = asyncio.current_task()  # type: ignore[assignment]
            with suppress(asyncio.CancelledError):  # stop() cancels this task
                await self.server.serve_forever(self._started)

        try:
            asyncio.run(main())
        except BaseException as exc:  # reported by start()
            self._error = exc
            self._started.set()


@contextmanager
def serve_in_background(policy: ChunkPolicy, **server_kwargs: Any) -> Iterator[BackgroundServer]:
    """Run a `PolicyServer` (keyword args as its constructor; port defaults to a free one)
    for the duration of a `with` block."""
    server_kwargs.setdefault("port", 0)
    background = BackgroundServer(PolicyServer(policy, **server_kwargs))
    background.start()
    try:
        yield background
    finally:
        background.stop()


@dataclasses.dataclass(frozen=True)
class ServeArgs:
    """Serve a TacVLA policy over the openpi WebSocket protocol."""

    checkpoint: Path | None = None
    """checkpoint directory written by `tacvla train`"""
    config: str | None = None
    """model config name (with --random-init), e.g. `tiny`"""
    random_init: bool = False
    """serve an untrained model of --config (wiring tests without a checkpoint)"""
    state_dim: int = 8
    """robot state dimension (with --random-init)"""
    action_dim: int = 7
    """robot action dimension (with --random-init)"""
    prompt: str | None = None
    """default prompt for requests without one (clients may always send their own)"""
    host: str = "127.0.0.1"
    """interface to bind; 0.0.0.0 exposes the policy to the network"""
    port: int = 8000
    api_key: str | None = None
    """required client key; visible in `ps`: prefer --api-key-file or TACVLA_API_KEY"""
    api_key_file: Path | None = None
    """file whose first line is the required client key"""
    max_message_mib: float = 8.0
    """largest request accepted, in MiB"""
    device: str = "cpu"
    pad: Literal["sim", "3d-vitac"] | None = None
    """the tactile pad the robot sends (`tacvla.contact_rule.PAD_RULES`): a policy trained
    with another contact rule is reported at start-up"""


def _load_policy(args: ServeArgs) -> ChunkPolicy:
    if args.checkpoint is None and not (args.config is not None and args.random_init):
        raise SystemExit("tacvla serve: give --checkpoint DIR, or --config NAME --random-init")
    # Imported here so that the server (and its tests) never need the model stack.
    from tacvla.model import inference

    if args.checkpoint is not None:
        extra = {} if args.prompt is None else {"prompt": args.prompt}
        return inference.load_policy(args.checkpoint, device=args.device, **extra)
    assert args.config is not None
    return inference.random_policy(args.config, args.state_dim, args.action_dim, prompt=args.prompt)


def main(argv: list[str]) -> None:
    args = tyro.cli(ServeArgs, args=argv, prog="tacvla serve")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    api_key = resolve_api_key(args.api_key, args.api_key_file)
    if api_key is None and args.host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("binding %s without an API key: anyone on the network can connect", args.host)
    policy = _load_policy(args)
    server = PolicyServer(
        policy,
        host=args.host,
        port=args.port,
        api_key=api_key,
        max_message_bytes=int(args.max_message_mib * 2**20),
    )
    log.info("policy metadata: %s", {k: v for k, v in server.metadata.items() if k != "prompt"})
    if args.pad is not None:
        check_pad_rule(metadata_rule(server.metadata), PAD_RULES[args.pad], "tacvla serve")
    try:
        asyncio.run(server.serve_forever())
    except KeyboardInterrupt:
        log.info("stopped")
