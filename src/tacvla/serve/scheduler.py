"""`InferenceScheduler`: the one inference thread, shared in turn by every connection.

Fairness: the server lets each connection have one request in flight (it reads nothing
more from it until the reply is sent), and the scheduler serves requests oldest first, so
a client's next request always queues behind every other client's current one: round
robin, whatever rate a client sends at.

Micro-batching (`max_batch > 1`; a deliberate addition to openpi, which runs one request
at a time): when the worker is free it takes every waiting request with the same array
shapes as the oldest one, up to `max_batch`, and runs them as one `infer_batch` call;
per-request results go back to their own connections. If fewer than `max_batch` are
waiting and some connection could still send (`may_join`), it waits up to
`batch_window_s` for them. A lone client never waits: nobody else can join.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import logging
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from contextlib import suppress
from typing import Any

import numpy as np

from tacvla.interface import ChunkPolicy, InferResult

log = logging.getLogger(__name__)

# One outcome per request: the policy's result or the exception it raised for it.
Outcome = InferResult | Exception


@dataclasses.dataclass(frozen=True)
class Scheduled:
    """What a request's caller gets back."""

    result: InferResult
    infer_ms: float  # the policy call's time (the whole batch's when batched)
    batch_size: int


@dataclasses.dataclass
class _Pending:
    observation: Mapping[str, Any]
    signature: tuple[Any, ...]
    future: asyncio.Future[tuple[Outcome, float, int]]


def _signature(observation: Mapping[str, Any]) -> tuple[Any, ...]:
    """Requests batch together only if their arrays stack (same keys, shapes, dtypes)."""
    return tuple(
        sorted(
            (key, value.shape, value.dtype.str) if isinstance(value, np.ndarray) else (key,)
            for key, value in observation.items()
        )
    )


class InferenceScheduler:
    """Runs `policy` on one worker thread for any number of concurrent callers.

    Args:
        policy: the shared policy; batches need its optional `infer_batch(observations)`.
        max_batch: most requests per policy call (1: no batching).
        batch_window_s: how long a partial batch waits for more requests.
        may_join: whether another request could still arrive now (the server: some open
            connection has no request queued).
    """

    def __init__(
        self,
        policy: ChunkPolicy,
        *,
        max_batch: int = 1,
        batch_window_s: float = 0.002,
        may_join: Callable[[], bool] = lambda: False,
    ) -> None:
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        infer_batch = getattr(policy, "infer_batch", None)
        if max_batch > 1 and infer_batch is None:
            log.info("%s has no infer_batch: one request per call", type(policy).__name__)
            max_batch = 1
        self._policy = policy
        self._infer_batch: Callable[[Sequence[Mapping[str, Any]]], list[InferResult]] | None = (
            infer_batch if max_batch > 1 else None
        )
        self.max_batch = max_batch
        self._window = batch_window_s
        self._may_join = may_join
        self._queue: deque[_Pending] = deque()
        self._arrived = asyncio.Event()
        self._executor = concurrent.futures.ThreadPoolExecutor(1, "tacvla-infer")
        self.batches = 0  # policy calls so far
        self.requests = 0  # requests answered so far

    @property
    def waiting(self) -> int:
        """Requests queued, not yet handed to the policy."""
        return len(self._queue)

    async def infer(self, observation: Mapping[str, Any]) -> Scheduled:
        """Queue one validated observation; raises what the policy raised for it."""
        future: asyncio.Future[tuple[Outcome, float, int]] = (
            asyncio.get_running_loop().create_future()
        )
        self._queue.append(_Pending(observation, _signature(observation), future))
        self._arrived.set()
        outcome, infer_ms, batch_size = await future
        if isinstance(outcome, Exception):
            raise outcome
        return Scheduled(outcome, infer_ms, batch_size)

    async def run(self) -> None:
        """The dispatch loop; runs until cancelled (then fails what is still queued)."""
        loop = asyncio.get_running_loop()
        try:
            while True:
                while not self._queue:
                    self._arrived.clear()
                    await self._arrived.wait()
                if self.max_batch > 1:
                    await self._gather(loop)
                batch = self._take()
                observations = [pending.observation for pending in batch]
                outcomes, infer_ms = await loop.run_in_executor(
                    self._executor, self._run, observations
                )
                self.batches += 1
                self.requests += len(batch)
                for pending, outcome in zip(batch, outcomes, strict=True):
                    if not pending.future.done():  # its caller may have gone
                        pending.future.set_result((outcome, infer_ms, len(batch)))
        finally:
            for pending in self._queue:
                pending.future.cancel()
            self._queue.clear()

    def close(self) -> None:
        self._executor.shutdown(wait=True)

    async def _gather(self, loop: asyncio.AbstractEventLoop) -> None:
        """Wait up to the window for a partial batch to fill, while anyone could join."""
        deadline = loop.time() + self._window
        while len(self._queue) < self.max_batch and self._may_join():
            remaining = deadline - loop.time()
            if remaining <= 0:
                return
            self._arrived.clear()
            with suppress(TimeoutError):
                await asyncio.wait_for(self._arrived.wait(), remaining)

    def _take(self) -> list[_Pending]:
        """The oldest request and, oldest first, the waiting ones that stack with it."""
        head = self._queue.popleft()
        batch, kept = [head], deque[_Pending]()
        while self._queue and len(batch) < self.max_batch:
            pending = self._queue.popleft()
            (batch if pending.signature == head.signature else kept).append(pending)
        kept.extend(self._queue)
        self._queue = kept
        return batch

    def _run(self, observations: list[Mapping[str, Any]]) -> tuple[list[Outcome], float]:
        """On the worker thread: one policy call, or one per request when batching is off
        or a batch failed (so that a bad request's error reaches its own client only)."""
        start = time.perf_counter()
        if len(observations) > 1 and self._infer_batch is not None:
            try:
                results: list[Outcome] = list(self._infer_batch(observations))
                return results, (time.perf_counter() - start) * 1e3
            except Exception:
                log.warning("a batch of %d failed; running it one by one", len(observations))
        outcomes: list[Outcome] = []
        for observation in observations:
            try:
                outcomes.append(self._policy.infer(observation))
            except Exception as exc:
                outcomes.append(exc)
        return outcomes, (time.perf_counter() - start) * 1e3
