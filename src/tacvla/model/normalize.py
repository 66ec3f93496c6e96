"""Normalization of state, actions and tactile maps from LeRobot-style statistics.

Statistics come as `{key: {"mean", "std", "min", "max", "q01", "q99": list}}` (LeRobot's
`meta/stats.json`). A `Normalizer` keeps them as buffers, so they travel inside the model's
state dict and its checkpoint.

- quantile (pi0.5 default): y = (x - q01) / (q99 - q01 + eps) * 2 - 1
- zscore: y = (x - mean) / (std + eps)

A constant dimension (q99 == q01, std == 0) would divide by ~eps and blow the loss up (a
known pi0.5 failure), so the denominator is floored at `min_range`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import nn

from tacvla.model.configs import NormalizationMode

Stats = Mapping[str, Mapping[str, Sequence[float] | Sequence[Sequence[float]]]]
EPS = 1e-6


class Normalizer(nn.Module):
    """Normalizes one feature (`key`) with its statistics; shapes broadcast over (..., *F).

    `reduce=True` pools the statistics over all elements (a scalar offset and scale): used for
    the tactile map, where a taxel never pressed in the data would otherwise get a zero range.
    """

    def __init__(
        self,
        key: str,
        stats: Stats,
        mode: NormalizationMode,
        reduce: bool = False,
        min_range: float = 1e-2,
    ) -> None:
        super().__init__()
        if key not in stats:
            raise ValueError(f"stats: missing key {key!r}; got keys {sorted(stats)}")
        needed = ("q01", "q99") if mode == "quantile" else ("mean", "std")
        missing = [s for s in needed if s not in stats[key]]
        if missing:
            raise ValueError(f"stats[{key!r}]: missing {missing} for {mode} normalization")
        self.key, self.mode = key, mode
        low, high = (torch.tensor(stats[key][s], dtype=torch.float32) for s in needed)
        if reduce:
            if mode == "quantile":
                low, high = low.min(), high.max()
            else:
                low, high = low.mean(), high.max()
        if mode == "quantile":
            scale = (high - low + EPS).clamp_min(min_range) / 2
            offset = low + scale  # so that y = (x - offset) / scale spans [-1, 1] on [q01, q99]
        else:
            scale, offset = (high + EPS).clamp_min(min_range), low
        self.offset = nn.Buffer(offset)
        self.scale = nn.Buffer(scale)

    @property
    def dim(self) -> int:
        """Size of the feature's last axis (1 for a reduced normalizer)."""
        return int(self.offset.shape[-1]) if self.offset.ndim else 1

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.offset) / self.scale

    def unnormalize(self, y: torch.Tensor) -> torch.Tensor:
        return y * self.scale + self.offset
