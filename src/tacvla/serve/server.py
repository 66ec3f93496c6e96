"""`tacvla serve`: one loaded `ChunkPolicy` behind the openpi WebSocket protocol.

The unmodified `openpi_client.websocket_client_policy.WebsocketClientPolicy` connects:

1. handshake. `GET /healthz` answers 200 without a key. With an API key configured, a
   client must send `Authorization: Api-Key <key>` (what openpi-client sends) or is
   refused with HTTP 401 (constant-time comparison); an address with
   `max_failed_handshakes` refusals in a minute gets HTTP 429 until the minute is over.
2. the server sends one msgpack frame: the policy's metadata (`action_horizon`,
   `action_dim`, `prompt`, `observation_spec`), enough to build a valid request.
3. per request: the client sends an observation map (msgpack-numpy); the server replies
   `{"actions": (H, A) float32, "contact": bool, "tactile_activity": float,
   "server_timing": {"infer_ms", "total_ms", "batch_size"}}`.

Errors, a deliberate difference from openpi: openpi's server sends a traceback as a text
frame and closes. We send a text frame too (openpi-client turns any text frame into a
`RuntimeError` carrying it), prefixed `ObservationError:` for a bad request,
`ModelOutputError:` when the model produced NaN or inf actions (the checkpoint is at fault,
not the request), `InternalError:` for another policy failure (the traceback goes to the
server's log) or `ServerBusy:` when the requests already queued hold `max_queued_bytes`,
and keep the connection open: the client may fix its observation and send again. An error
text names keys and sizes and never quotes the request; it is at most `MAX_ERROR_CHARS`
long. Messages above `max_message_bytes` close that connection (WebSocket code 1009).

Bounds, so that one client cannot hold memory or time that belong to all:
- backpressure: a connection has at most one request in flight; the server reads nothing
  more from it (not even a ping) until that request's reply is sent. A client that never
  reads its replies stalls only itself, and the keep-alive ping it cannot answer closes it.
- `max_queued_bytes`: requests received and not yet answered, all connections together;
  one that would exceed it is refused (`ServerBusy:`) without being decoded.
- a request's msgpack structure (map keys, list items, nesting, object count, string
  bytes: `structure.MessageLimits`) is checked from its headers before it is decoded, and
  decoding runs on its own thread, off the event loop that answers handshakes and I/O.
- when a client leaves, freed memory is handed back to the operating system
  (glibc's `malloc_trim`; Python's allocator keeps freed large buffers otherwise).

Concurrency: every connection shares one policy; inference runs in a single worker thread
(`scheduler.InferenceScheduler`), oldest request first, so each client's next request
waits behind everybody's current one. With `max_batch > 1` requests waiting together run
as one batched forward pass (on by default for policies with `infer_batch`: with the tiny
model on 2 CPU cores it tripled the throughput at 16 clients and left a lone client's
latency unchanged, `results/bench/serve_concurrency_tiny.json`; `--max-batch 1` turns it
off).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import ctypes
import ctypes.util
import dataclasses
import hmac
import logging
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator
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
    SERVER_BUSY,
    ProtocolError,
    pack,
    resolve_api_key,
    unpack,
    validate_observation,
)
from tacvla.serve.scheduler import InferenceScheduler
from tacvla.serve.structure import DEFAULT_LIMITS, MessageLimits, check_structure

log = logging.getLogger(__name__)

REQUIRED_METADATA = ("action_horizon", "action_dim", "prompt", "observation_spec")
REFUSAL_LOG_INTERVAL_S = 60.0  # refused handshakes: one line, then a count per interval
FAILED_HANDSHAKE_WINDOW_S = 60.0  # `max_failed_handshakes` counts refusals this far back
RELEASE_DELAY_S = 0.5  # after a client leaves, freed memory is handed back this much later
_TRACKED_ADDRESSES = 4096  # failed-handshake bookkeeping is pruned beyond this many


@dataclasses.dataclass
class ServerStats:
    """Counters for tests, benchmarks and operators (read on the server's event loop)."""

    requests: int = 0  # requests answered (replies and error texts)
    queued_bytes: int = 0  # bytes of requests received and not yet answered
    peak_queued_bytes: int = 0
    busy_refusals: int = 0  # requests refused because `max_queued_bytes` was reached
    structure_refusals: int = 0  # requests refused from their msgpack headers
    throttled_handshakes: int = 0  # handshakes refused by the per-address limit (429)
    memory_releases: int = 0  # times freed memory was handed back (clients leaving)


def check_settings(port: int, max_message_bytes: int, max_queued_bytes: int, max_batch: int):
    """`PolicyServer`'s settings, checked (`tacvla serve` calls it before loading a model)."""
    if not 0 <= port <= 65535:
        raise ValueError(f"port must be in 0..65535 (0 picks a free one), got {port}")
    if max_batch < 1:
        raise ValueError(f"max_batch must be >= 1, got {max_batch}")
    if max_queued_bytes < max_message_bytes:
        raise ValueError(
            f"max_queued_bytes ({max_queued_bytes}) must hold at least one message of "
            f"max_message_bytes ({max_message_bytes})"
        )


class PolicyServer:
    """Serves one `ChunkPolicy` to any number of openpi clients.

    Args:
        policy: the loaded policy, shared by every connection.
        host: interface to bind; loopback unless you mean to expose it.
        port: TCP port; 0 picks a free one (see `port` once serving).
        api_key: if set, clients must send `Authorization: Api-Key <api_key>`.
        max_message_bytes: largest request accepted; bigger ones close the connection.
        max_queued_bytes: requests received and not yet answered, all clients together.
        limits: the msgpack structure a request may have.
        max_batch: requests per forward pass (1: no micro-batching; the policy needs
            `infer_batch` for more).
        batch_window_ms: how long a partial batch waits for more requests.
        max_failed_handshakes: refused handshakes per address per minute before that
            address gets HTTP 429 for the rest of the minute (0: no limit).
    """

    def __init__(
        self,
        policy: ChunkPolicy,
        *,
        host: str = "127.0.0.1",
        port: int = 8000,
        api_key: str | None = None,
        max_message_bytes: int = 8 * 2**20,
        max_queued_bytes: int = 256 * 2**20,
        limits: MessageLimits = DEFAULT_LIMITS,
        max_batch: int = 16,
        batch_window_ms: float = 2.0,
        max_failed_handshakes: int = 20,
    ) -> None:
        metadata = dict(policy.metadata)
        missing = [name for name in REQUIRED_METADATA if name not in metadata]
        if missing:
            raise ValueError(f"policy metadata lacks {missing}; it has {sorted(metadata)}")
        check_settings(port, max_message_bytes, max_queued_bytes, max_batch)
        self._policy = policy
        self._metadata = metadata
        self._metadata_frame = pack(metadata)
        self._host, self._port = host, port
        self._api_key = api_key or None
        self._max_message_bytes = max_message_bytes
        self._max_queued_bytes = max_queued_bytes
        self._limits = limits
        self._max_batch, self._batch_window_s = max_batch, batch_window_ms / 1e3
        self._max_failed_handshakes = max_failed_handshakes
        self._failed_handshakes: dict[str, deque[float]] = {}
        self._scheduler: InferenceScheduler | None = None
        self._decoder: concurrent.futures.ThreadPoolExecutor | None = None
        self._server: Server | None = None
        self._refusals_logged_at = -math.inf
        self._refusals_unlogged = 0
        self._open = 0  # connections past the metadata frame
        self._scheduled = 0  # requests handed to the scheduler and not yet back
        self._trim_pending = False
        self.stats = ServerStats()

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

    @property
    def scheduler(self) -> InferenceScheduler | None:
        return self._scheduler

    async def serve_forever(self, started: threading.Event | None = None) -> None:
        """Serve until cancelled. Sets `started` once the socket is bound."""
        self._scheduler = InferenceScheduler(
            self._policy,
            max_batch=self._max_batch,
            batch_window_s=self._batch_window_s,
            may_join=lambda: self._open > self._scheduled,
        )
        self._decoder = concurrent.futures.ThreadPoolExecutor(1, "tacvla-decode")
        dispatch = asyncio.create_task(self._scheduler.run())
        try:
            async with serve(
                self._handle,
                self._host,
                self._port,
                process_request=self._process_request,
                max_size=self._max_message_bytes,
                # Pause reading as soon as one frame is buffered; `_handle` keeps it paused
                # until the reply is sent (the default read-ahead is 16 messages).
                max_queue=0,
                compression=None,  # images compress poorly; openpi-client disables it too
            ) as server:
                self._server = server
                log.info("serving on ws://%s:%d", self._host, self.port)
                if started is not None:
                    started.set()
                await server.serve_forever()
        finally:
            dispatch.cancel()
            with suppress(asyncio.CancelledError):
                await dispatch
            self._scheduler.close()
            self._decoder.shutdown(wait=True)

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path == "/healthz":
            return connection.respond(HTTPStatus.OK, "OK\n")
        if self._api_key is not None:
            address = _host_of(connection)
            if self._throttled(address):
                self.stats.throttled_handshakes += 1
                return connection.respond(
                    HTTPStatus.TOO_MANY_REQUESTS, "too many failed handshakes; retry later\n"
                )
            sent = request.headers.get_all("Authorization")
            if len(sent) > 1:
                self._refuse(connection, address, "several Authorization headers")
                return connection.respond(HTTPStatus.BAD_REQUEST, "send one Authorization header\n")
            # Header values arrive as surrogate-escaped str: encode them back byte for byte.
            given = sent[0].encode("utf-8", "surrogateescape") if sent else b""
            if not hmac.compare_digest(given, f"Api-Key {self._api_key}".encode()):
                self._refuse(connection, address, "missing or wrong API key")
                return connection.respond(HTTPStatus.UNAUTHORIZED, "missing or wrong API key\n")
        return None

    def _throttled(self, address: str) -> bool:
        """Whether `address` used up its failed handshakes for the current window."""
        failures = self._failed_handshakes.get(address)
        if not self._max_failed_handshakes or failures is None:
            return False
        horizon = time.monotonic() - FAILED_HANDSHAKE_WINDOW_S
        while failures and failures[0] < horizon:
            failures.popleft()
        return len(failures) >= self._max_failed_handshakes

    def _refuse(self, connection: ServerConnection, address: str, reason: str) -> None:
        now = time.monotonic()
        if len(self._failed_handshakes) >= _TRACKED_ADDRESSES:  # forget quiet addresses
            horizon = now - FAILED_HANDSHAKE_WINDOW_S
            for stale in [a for a, f in self._failed_handshakes.items() if f[-1] < horizon]:
                del self._failed_handshakes[stale]
        self._failed_handshakes.setdefault(address, deque()).append(now)
        self._log_refusal(connection, reason)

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
        self._open += 1
        try:
            await connection.send(self._metadata_frame)
            while True:
                message = await connection.recv()
                # One request in flight: read nothing more from this client until its reply
                # is sent (`max_queue=0` paused reading when the frame came in; recv()
                # resumed it).
                connection.transport.pause_reading()
                try:
                    reply = await self._answer(message)
                    del message
                    await connection.send(reply)
                finally:
                    connection.transport.resume_reading()
        except ConnectionClosed:
            pass  # a client vanishing (even mid-request) concerns only itself
        finally:
            self._open -= 1
            log.info("client %s left", connection.remote_address)
            # The connection's buffers are freed only after this handler returns: trim a
            # moment later, once for any number of clients leaving together.
            if not self._trim_pending:
                self._trim_pending = True
                asyncio.get_running_loop().call_later(RELEASE_DELAY_S, self._release_memory)

    def _release_memory(self) -> None:
        self._trim_pending = False
        if _malloc_trim is None or self._decoder is None:
            return
        with suppress(RuntimeError):  # the decoder is gone once the server stops
            self._decoder.submit(_malloc_trim, 0)
            self.stats.memory_releases += 1

    async def _answer(self, message: str | bytes) -> str | bytes:
        """The reply to one request, or an error text; accounts its bytes while queued."""
        size = len(message)
        stats = self.stats
        stats.requests += 1
        if stats.queued_bytes + size > self._max_queued_bytes:
            stats.busy_refusals += 1
            return (
                f"{SERVER_BUSY}: the requests already queued hold {stats.queued_bytes} of "
                f"{self._max_queued_bytes} bytes; this one has {size}: send it again later"
            )
        stats.queued_bytes += size
        stats.peak_queued_bytes = max(stats.peak_queued_bytes, stats.queued_bytes)
        try:
            return await self._reply(message)
        finally:
            stats.queued_bytes -= size

    def _decode(self, message: str | bytes) -> dict[str, Any]:
        """On the decode thread: headers, then msgpack-numpy, then the observation spec."""
        if isinstance(message, (bytes, bytearray, memoryview)):
            try:
                check_structure(message, self._limits)
            except ProtocolError:
                self.stats.structure_refusals += 1
                raise
        return validate_observation(
            unpack(message), self._metadata["observation_spec"], self._metadata["prompt"]
        )

    async def _reply(self, message: str | bytes) -> str | bytes:
        """The binary reply to one request, or an error text frame."""
        start = time.perf_counter()
        loop = asyncio.get_running_loop()
        try:
            observation = await loop.run_in_executor(self._decoder, self._decode, message)
        except ProtocolError as exc:
            return _error_text(OBSERVATION_ERROR, exc)
        del message
        assert self._scheduler is not None
        self._scheduled += 1
        try:
            scheduled = await self._scheduler.infer(observation)
            result = scheduled.result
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
            return _error_text(MODEL_OUTPUT_ERROR, exc)
        except ValueError as exc:  # the ChunkPolicy contract for bad input
            return _error_text(OBSERVATION_ERROR, exc)
        except Exception as exc:
            log.exception("inference failed")  # the traceback stays in the server's log
            return _error_text(INTERNAL_ERROR, f"{type(exc).__name__}: {exc}")
        finally:
            self._scheduled -= 1
        total_ms = (time.perf_counter() - start) * 1e3
        reply["server_timing"] = {
            "infer_ms": scheduled.infer_ms,
            "total_ms": total_ms,
            "batch_size": scheduled.batch_size,
        }
        return pack(reply)


def _host_of(connection: ServerConnection) -> str:
    address = connection.remote_address
    return str(address[0]) if isinstance(address, tuple) and address else str(address)


def _find_malloc_trim() -> Any:
    """glibc's `malloc_trim`, or None elsewhere (macOS, musl): freed memory is then kept
    by the allocator, as before."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


_malloc_trim = _find_malloc_trim()


def _error_text(prefix: str, error: Exception | str) -> str:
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
    max_queued_mib: float = 256.0
    """requests received and not yet answered, all clients together, in MiB"""
    max_batch: int = 16
    """requests per forward pass (micro-batching; 1 = off; benchmarks/serve_latency.py)"""
    batch_window_ms: float = 2.0
    """how long a partial batch waits for more requests (with --max-batch > 1)"""
    device: str = "cpu"
    compile: bool = False
    """denoise through `torch.compile`: faster chunks once the first one has compiled (seconds;
    needs a C++ compiler on CPU)"""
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
        return inference.load_policy(
            args.checkpoint, device=args.device, compiled=args.compile, **extra
        )
    assert args.config is not None
    policy = inference.random_policy(
        args.config, args.state_dim, args.action_dim, prompt=args.prompt
    )
    policy.compiled = args.compile
    return policy


def main(argv: list[str]) -> None:
    args = tyro.cli(ServeArgs, args=argv, prog="tacvla serve")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    api_key = resolve_api_key(args.api_key, args.api_key_file)
    if api_key is None and args.host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("binding %s without an API key: anyone on the network can connect", args.host)
    max_message_bytes = int(args.max_message_mib * 2**20)
    max_queued_bytes = int(args.max_queued_mib * 2**20)
    check_settings(
        args.port, max_message_bytes, max_queued_bytes, args.max_batch
    )  # before the model loads
    policy = _load_policy(args)
    server = PolicyServer(
        policy,
        host=args.host,
        port=args.port,
        api_key=api_key,
        max_message_bytes=max_message_bytes,
        max_queued_bytes=max_queued_bytes,
        max_batch=args.max_batch,
        batch_window_ms=args.batch_window_ms,
    )
    log.info("policy metadata: %s", {k: v for k, v in server.metadata.items() if k != "prompt"})
    if args.pad is not None:
        check_pad_rule(metadata_rule(server.metadata), PAD_RULES[args.pad], "tacvla serve")
    try:
        asyncio.run(server.serve_forever())
    except KeyboardInterrupt:
        log.info("stopped")
