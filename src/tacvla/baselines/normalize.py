"""Min/max normalization to [-1, 1], as the public Diffusion Policy and DP3 code does.

Statistics come as LeRobot-style dictionaries `{key: {"min": [...], "max": [...], ...}}` and
are kept as buffers, so they travel in the model's state dict and its checkpoint.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

# Ranges narrower than this are treated as constant: dividing by them would blow a
# dimension that never moved in the demonstrations up to huge values at test time.
RANGE_EPS = 1e-4


class MinMaxNormalizer(nn.Module):
    """Maps a feature with per-dimension bounds [min, max] to [-1, 1] and back.

    A constant dimension (max - min < RANGE_EPS) is shifted so its value maps to 0 and is
    not scaled, like diffusion_policy's `SingleFieldLinearNormalizer` in "limits" mode; on
    the way back it is the constant itself, so a dimension the demonstrations never moved
    (say, an unused gripper) is never driven by the model's output there.
    `minimum` / `maximum` broadcast against the trailing axes of the inputs.
    """

    scale: Tensor
    offset: Tensor
    constant: Tensor
    minimum: Tensor

    def __init__(self, minimum: Tensor, maximum: Tensor) -> None:
        super().__init__()
        minimum, maximum = minimum.float(), maximum.float()
        span = maximum - minimum
        constant = span < RANGE_EPS
        scale = torch.where(constant, torch.ones_like(span), 2.0 / span.clamp_min(RANGE_EPS))
        offset = torch.where(constant, -minimum, -1.0 - scale * minimum)
        self.register_buffer("scale", scale)
        self.register_buffer("offset", offset)
        self.register_buffer("constant", constant)
        self.register_buffer("minimum", minimum)

    def forward(self, x: Tensor) -> Tensor:
        return x * self.scale + self.offset

    def unnormalize(self, x: Tensor) -> Tensor:
        return torch.where(self.constant, self.minimum, (x - self.offset) / self.scale)

    @classmethod
    def from_stats(
        cls, stats: Mapping[str, Mapping[str, Any]], key: str, shape: Sequence[int]
    ) -> MinMaxNormalizer:
        """Per-dimension bounds of `key`, reshaped to `shape` (the feature's trailing shape).

        Raises ValueError naming the key when it or its min/max is missing or mis-sized."""
        bounds = _bounds(stats, key)
        try:
            minimum, maximum = (b.reshape(tuple(shape)) for b in bounds)
        except RuntimeError as error:
            raise ValueError(
                f"stats[{key!r}] min/max have {bounds[0].numel()} values, "
                f"expected {int(torch.Size(shape).numel())} (shape {tuple(shape)})"
            ) from error
        return cls(minimum, maximum)

    @classmethod
    def envelope_from_stats(
        cls, stats: Mapping[str, Mapping[str, Any]], key: str, size: int
    ) -> MinMaxNormalizer:
        """Bounds per trailing dimension of size `size`, enveloping every leading index:
        point-cloud stats come per point, (N, 3), while DP3 normalizes each axis."""
        minimum, maximum = _bounds(stats, key)
        if minimum.numel() % size:
            raise ValueError(
                f"stats[{key!r}] min/max have {minimum.numel()} values, not a multiple of {size}"
            )
        return cls(minimum.reshape(-1, size).amin(0), maximum.reshape(-1, size).amax(0))

    @classmethod
    def scalar_from_stats(
        cls, stats: Mapping[str, Mapping[str, Any]], key: str, default: tuple[float, float]
    ) -> MinMaxNormalizer:
        """One range shared by every dimension of `key` (the smallest min, the largest max),
        or `default` when the stats do not have the key."""
        if key not in stats:
            low, high = default
        else:
            minimum, maximum = _bounds(stats, key)
            low, high = float(minimum.min()), float(maximum.max())
        return cls(torch.tensor(low), torch.tensor(high))


def feature_size(stats: Mapping[str, Mapping[str, Any]], key: str) -> int:
    """Number of dimensions of `key` as its stats describe it."""
    return int(_bounds(stats, key)[0].numel())


def _bounds(stats: Mapping[str, Mapping[str, Any]], key: str) -> tuple[Tensor, Tensor]:
    if key not in stats:
        raise ValueError(f"normalization stats have no entry {key!r} (found {sorted(stats)})")
    entry = stats[key]
    missing = [name for name in ("min", "max") if name not in entry]
    if missing:
        raise ValueError(f"stats[{key!r}] lacks {missing}: min/max normalization needs both")
    minimum = torch.as_tensor(entry["min"], dtype=torch.float32).flatten()
    maximum = torch.as_tensor(entry["max"], dtype=torch.float32).flatten()
    if minimum.shape != maximum.shape:
        raise ValueError(
            f"stats[{key!r}] min has {minimum.numel()} values but max has {maximum.numel()}"
        )
    return minimum, maximum
