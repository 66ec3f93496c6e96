"""`EchoPolicy`: a model-free `ChunkPolicy` for tests, benchmarks and client wiring checks.

Its actions are a known function of the request, so a caller can tell its own reply from
anybody else's: `actions[h, a] = state[0] + h`. Its contact flag follows `contact_rule`
(the simulated pad's by default), which its metadata publishes as a trained policy's does.
`infer_batch` answers several requests for the price of one (`delay_s` once per batch), as
a batched forward pass would.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from tacvla import keys
from tacvla.contact_rule import METADATA_KEY, SIM_PAD, ContactRule
from tacvla.interface import InferResult
from tacvla.serve.protocol import observation_spec_entry


class EchoPolicy:
    """Deterministic stand-in for a trained policy (no weights, optional fake compute time)."""

    def __init__(
        self,
        *,
        action_horizon: int = 10,
        state_dim: int = 8,
        action_dim: int = 7,
        image_shape: tuple[int, int, int] = (96, 96, 3),
        prompt: str = "echo",
        contact_rule: ContactRule = SIM_PAD,
        delay_s: float = 0.0,
    ) -> None:
        self.action_horizon, self.action_dim = action_horizon, action_dim
        self.contact_rule = contact_rule
        self.delay_s = delay_s
        self.calls = 0
        self.batch_sizes: list[int] = []  # one entry per infer / infer_batch call
        spec = {key: observation_spec_entry(image_shape, np.uint8) for key in keys.IMAGE_KEYS}
        spec[keys.STATE] = observation_spec_entry((state_dim,), np.float32)
        spec[keys.TACTILE] = observation_spec_entry(keys.TACTILE_SHAPE, np.float32)
        self._metadata: dict[str, Any] = {
            "action_horizon": action_horizon,
            "action_dim": action_dim,
            "prompt": prompt,
            "observation_spec": spec,
            METADATA_KEY: contact_rule.as_dict(),
        }

    @property
    def metadata(self) -> dict[str, Any]:
        return self._metadata

    def fake_observation(self, marker: float = 0.0, pressed: bool = False) -> dict[str, Any]:
        """A valid request whose reply echoes `marker`; `pressed` lights a 3 x 3 patch."""
        spec = self._metadata["observation_spec"]
        observation: dict[str, Any] = {
            key: np.zeros(entry["shape"], dtype=entry["dtype"]) for key, entry in spec.items()
        }
        observation[keys.STATE][0] = marker
        if pressed:
            observation[keys.TACTILE][5:8, 2:5] = 100.0
        return observation

    def infer(self, observation: Mapping[str, Any]) -> InferResult:
        return self.infer_batch([observation])[0]

    def infer_batch(self, observations: Sequence[Mapping[str, Any]]) -> list[InferResult]:
        if self.delay_s:
            time.sleep(self.delay_s)
        self.batch_sizes.append(len(observations))
        return [self._echo(observation) for observation in observations]

    def _echo(self, observation: Mapping[str, Any]) -> InferResult:
        state = np.asarray(observation[keys.STATE], dtype=np.float32)  # (S,)
        tactile = np.asarray(observation[keys.TACTILE], dtype=np.float32)  # (15, 8)
        if tactile.shape != keys.TACTILE_SHAPE:
            raise ValueError(
                f"{keys.TACTILE!r}: expected {keys.TACTILE_SHAPE}, got {tactile.shape}"
            )
        self.calls += 1
        steps = np.arange(self.action_horizon, dtype=np.float32)[:, None]  # (H, 1)
        actions = np.broadcast_to(state[0] + steps, (self.action_horizon, self.action_dim))
        activity = int(self.contact_rule.activity(tactile))
        return {
            "actions": actions.astype(np.float32),
            "contact": activity > self.contact_rule.min_count,
            "tactile_activity": float(activity),
        }

    def reset(self) -> None:
        pass
