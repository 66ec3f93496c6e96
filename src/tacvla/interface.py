"""The two interfaces every method and every deployment path meets.

- `PolicyModel` is what training sees: one `torch.nn.Module` per method (TacVLA and its
  ablations, Diffusion Policy, DP3) that takes *raw* batches from the dataset reader
  (un-normalized, keyed by `tacvla.keys`) and normalizes inside, so its normalization
  statistics travel in its state dict.
- `ChunkPolicy` is what evaluation, the server and the robot see: raw observation
  dictionaries in (numpy, one frame, no batch axis), an action chunk in robot units out.

The flow: simulator | robot | dataset -> observation dict -> ChunkPolicy.infer -> chunk
-> ActionChunkBroker -> controller.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, NotRequired, Protocol, TypedDict, runtime_checkable

import numpy as np

if TYPE_CHECKING:  # only annotations need torch: `tacvla` and the server start without it
    import torch


class InferResult(TypedDict):
    """What `ChunkPolicy.infer` returns (and what the server sends back)."""

    actions: np.ndarray  # (H, A) float32, un-normalized, robot action units
    contact: bool  # the contact flag the gate saw (False for methods without a gate)
    tactile_activity: float  # number of taxels above the contact threshold
    gate: NotRequired[float]  # TacVLA's gate weight g in [0, 1] (0 / 1 unless graded)


class NonFiniteActionError(RuntimeError):
    """The model, not the observation, produced NaN or infinite actions (a damaged checkpoint
    or statistics, or a diverged training run)."""


def check_finite_actions(actions: np.ndarray) -> np.ndarray:
    """`actions` unchanged if every value is finite, else `NonFiniteActionError`: a robot
    must never receive a NaN target (every caller of `ChunkPolicy.infer` checks)."""
    finite = np.isfinite(actions)
    if not finite.all():
        raise NonFiniteActionError(
            f"the model produced non-finite actions ({int((~finite).sum())} of {finite.size} "
            "values NaN or inf); the checkpoint, its statistics or the training run is damaged"
        )
    return actions


@runtime_checkable
class ChunkPolicy(Protocol):
    """A policy that maps one raw observation to an action chunk."""

    @property
    def metadata(self) -> dict[str, Any]:
        """Served on connect: `action_horizon`, `action_dim`, `prompt`, `observation_spec`
        (key -> {"shape", "dtype"})."""
        ...

    def infer(self, observation: Mapping[str, Any]) -> InferResult:
        """`observation` holds `tacvla.keys` entries for one frame (no batch axis) and
        `keys.PROMPT`. Raises ValueError naming the key on bad input."""
        ...

    def reset(self) -> None:
        """Forget any per-episode state (observation history, debouncing)."""
        ...


@runtime_checkable
class PolicyModel(Protocol):
    """What the one training loop drives. Batches are dicts from the dataset reader:
    images uint8 (B, [T,] H, W, 3), state (B, [T,] S), tactile (B, [T,] 15, 8),
    action (B, H, A), action_is_pad (B, H), prompt list[str]."""

    # The model config it was built from (`Method.model_config`): its data spec and
    # executed steps per chunk are read from it (`Method.data_spec`, `Method.execute_steps`).
    config: Any

    def compute_loss(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """Scalar training loss for one raw batch."""
        ...

    def sample_actions(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """(B, H, A) un-normalized action chunks for a raw batch without actions."""
        ...
