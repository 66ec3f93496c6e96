"""`RemotePolicy`: a `ChunkPolicy` on the far side of openpi's own client.

It wraps the unmodified `openpi_client.websocket_client_policy.WebsocketClientPolicy`, so
`tacvla eval --remote ws://HOST:PORT` exercises exactly the path a real robot uses. The
observation is checked locally against the server's `observation_spec` first, so a bad
request fails fast with the same message the server would send.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from tacvla.interface import InferResult, NonFiniteActionError
from tacvla.serve.protocol import (
    INTERNAL_ERROR,
    MODEL_OUTPUT_ERROR,
    OBSERVATION_ERROR,
    SERVER_BUSY,
    validate_observation,
)


def parse_url(url: str) -> str:
    """Normalize `ws://HOST:PORT` (or `HOST:PORT`) and reject anything else."""
    split = urlsplit(url if "://" in url else f"ws://{url}")
    if split.scheme not in ("ws", "wss") or not split.hostname or split.port is None:
        raise ValueError(f"expected a policy server URL like ws://127.0.0.1:8000, got {url!r}")
    return f"{split.scheme}://{split.netloc}{split.path}"


class RemotePolicy:
    """A `ChunkPolicy` served by `tacvla serve` (or any openpi-protocol server).

    Connects in the constructor (as openpi-client does) and reads the server's metadata.
    `infer` raises ValueError for a request the server rejected (the connection stays
    usable), `NonFiniteActionError` when the served model produced NaN or inf actions, and
    RuntimeError for another server-side failure.
    """

    def __init__(self, url: str, api_key: str | None = None) -> None:
        # Imported here: openpi-client is a robot-side dependency (the `dev` extra).
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        self.url = parse_url(url)
        try:
            self._client = WebsocketClientPolicy(self.url, api_key=api_key)
        except OSError as exc:  # refused, unreachable, unknown host
            raise ConnectionError(f"cannot reach policy server {self.url}: {exc}") from exc
        self._metadata = dict(self._client.get_server_metadata())

    @property
    def metadata(self) -> dict[str, Any]:
        return self._metadata

    def infer(self, observation: Mapping[str, Any]) -> InferResult:
        request = validate_observation(
            observation, self._metadata["observation_spec"], self._metadata.get("prompt")
        )
        try:
            reply = self._client.infer(request)
        except RuntimeError as exc:
            message = str(exc).split("\n", 1)[-1]
            if message.startswith(f"{OBSERVATION_ERROR}:"):
                raise ValueError(message) from None
            if message.startswith(f"{MODEL_OUTPUT_ERROR}:"):
                raise NonFiniteActionError(f"policy server {self.url}: {message}") from None
            if message.startswith((f"{INTERNAL_ERROR}:", f"{SERVER_BUSY}:")):
                raise RuntimeError(f"policy server {self.url} failed: {message}") from None
            raise
        result: InferResult = {
            "actions": np.asarray(reply["actions"], dtype=np.float32),
            "contact": bool(reply["contact"]),
            "tactile_activity": float(reply["tactile_activity"]),
        }
        if "gate" in reply:
            result["gate"] = float(reply["gate"])
        return result

    def reset(self) -> None:
        # The openpi protocol has no reset message: per-episode state lives client-side.
        self._client.reset()

    def close(self) -> None:
        self._client._ws.close()  # openpi-client exposes no close(); its socket is _ws

    def __enter__(self) -> RemotePolicy:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
