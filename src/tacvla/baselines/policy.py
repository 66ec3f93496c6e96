"""`DiffusionBaseline`: the `PolicyModel` both diffusion baselines are.

Raw batch (keys from `tacvla.keys`, T = n_obs_steps past frames, H = horizon):
    per observation key: (B, T, *frame shape) as the method's encoder declares it, e.g.
    images uint8 (B, T, H_img, W_img, 3), state (B, T, S), tactile (B, T, 15, 8),
    point cloud (B, T, N, 3); action (B, H, A) and action_is_pad (B, H) for training.
The chunk starts at the current frame (the dataset's convention). Public Diffusion Policy
predicts from t - (T - 1) and drops the past steps at execution; predicting only the future
gives the same executed actions without spending capacity on the past.

Flow: validate -> observation encoder (normalizes inside) -> global condition (B, G)
-> `DiffusionHead` -> min/max un-normalization of actions.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, ClassVar, Protocol

import numpy as np
import torch
from torch import Tensor, nn

from tacvla import keys
from tacvla.baselines.config import NoiseConfig, TactileConfig, UnetConfig
from tacvla.baselines.diffusion_head import DiffusionHead
from tacvla.baselines.normalize import MinMaxNormalizer

# A frame shape with None where any size is accepted (image height / width).
FrameShape = tuple[int | None, ...]
# The only statistics the baselines read, and the only ones their checkpoints keep.
STATS_KEYS = (keys.ACTION, keys.STATE, keys.TACTILE, keys.POINT_CLOUD, keys.ENVIRONMENT_STATE)
BOUNDS = ("min", "max")
FrameSpec = dict[str, tuple[FrameShape, torch.dtype]]
# A frame key -> (the key of what stands in for it when cached, that frame's shape and dtype).
CachedSpec = dict[str, tuple[str, tuple[FrameShape, torch.dtype]]]


class ObservationEncoder(Protocol):
    """Turns validated raw observations into one condition vector per sample (an
    `nn.Module`: `ImageTactileEncoder`, `PointTactileEncoder`)."""

    cond_dim: int

    def frame_spec(self) -> FrameSpec:
        """key -> (shape of one frame, dtype) for every observation key it reads."""
        ...

    def cached_spec(self) -> CachedSpec:
        """The frame keys a batch may replace by cached features (a frozen image tower's
        cells, `tacvla.data.features`): training reads those, deployment the frames."""
        ...

    def __call__(self, observations: Mapping[str, Tensor]) -> Tensor:
        """{key: (B, T, *frame)} raw tensors -> (B, cond_dim)."""
        ...


class BaselineConfig(Protocol):
    """The fields every method config (`DiffusionPolicyConfig`, `DP3Config`, frozen
    dataclasses) has."""

    method: ClassVar[str]

    @property
    def horizon(self) -> int: ...
    @property
    def n_obs_steps(self) -> int: ...
    @property
    def execute_steps(self) -> int: ...
    @property
    def unet(self) -> UnetConfig: ...
    @property
    def noise(self) -> NoiseConfig: ...
    @property
    def tactile(self) -> TactileConfig: ...


class DiffusionBaseline(nn.Module):
    """Diffusion Policy or DP3, depending on the observation encoder it composes.

    `config` is kept as `self.config`; `config.training` records the public training
    recipe (AdamW 1e-4, betas, weight decay, EMA schedule, batch size) for the training
    loop. Every parameter trains. `sample_actions` follows the module's mode: in training
    mode images are randomly cropped, so call `.eval()` before deploying.
    """

    def __init__(
        self,
        config: BaselineConfig,
        stats: Mapping[str, Mapping[str, Any]],
        encoder: ObservationEncoder,
        action_normalizer: MinMaxNormalizer,
        action_dim: int,
    ) -> None:
        super().__init__()
        self.config = config
        # the min/max the model was built from, JSON-ready, for `save_baseline`
        self.stats = {
            key: {bound: np.asarray(stats[key][bound], float).ravel().tolist() for bound in BOUNDS}
            for key in STATS_KEYS
            if key in stats
        }
        self.horizon, self.n_obs_steps = config.horizon, config.n_obs_steps
        self.encoder = encoder
        self.action_normalizer = action_normalizer
        self.head = DiffusionHead(
            action_dim, config.horizon, encoder.cond_dim, config.unet, config.noise
        )

    @property
    def action_dim(self) -> int:
        return self.head.action_dim

    def set_sampling_noise_scale(self, scale: float) -> None:
        """Sample a flow-trained head from `scale` x N(0, I) (`NoiseConfig.objective`)."""
        if self.config.noise.objective != "flow":
            raise ValueError(
                f"a head trained by {self.config.noise.objective!r} does not sample from flow noise"
            )
        noise = dataclasses.replace(self.config.noise, sampling_noise_scale=scale)
        config: Any = self.config  # a frozen dataclass; `BaselineConfig` is its protocol
        self.config = dataclasses.replace(config, noise=noise)
        self.head.noise_config = noise

    def frame_spec(self) -> FrameSpec:
        """Every observation key the model reads, with one frame's shape and dtype."""
        return self.encoder.frame_spec()

    def compute_loss(self, batch: Mapping[str, Any]) -> Tensor:
        """Scalar denoising loss for a raw batch; padded chunk steps are masked out."""
        cond = self._condition(batch)
        batch_size = cond.shape[0]
        chunk = (batch_size, self.horizon)
        actions = checked_tensor(
            batch, keys.ACTION, (*chunk, self.action_dim), cond.device, torch.float32
        )
        is_pad = checked_tensor(batch, keys.ACTION_IS_PAD, chunk, cond.device, torch.bool)
        return self.head.loss(self.action_normalizer(actions), cond, ~is_pad)

    @torch.no_grad()
    def sample_actions(
        self, batch: Mapping[str, Any], generator: torch.Generator | None = None
    ) -> Tensor:
        """(B, H, A) un-normalized action chunks starting at the current frame."""
        return self.action_normalizer.unnormalize(
            self.head.sample(self._condition(batch), generator)
        )

    def _condition(self, batch: Mapping[str, Any]) -> Tensor:
        device = next(self.parameters()).device
        observations: dict[str, Tensor] = {}
        batch_size = None
        cached = self.encoder.cached_spec()
        for key, (frame, dtype) in self.frame_spec().items():
            if key not in batch and key in cached and cached[key][0] in batch:
                key, (frame, dtype) = cached[key]  # e.g. a camera's cached cells
            shape = (batch_size, self.n_obs_steps, *frame)
            observations[key] = checked_tensor(batch, key, shape, device, dtype)
            batch_size = observations[key].shape[0]
        return self.encoder(observations)  # (B, G)


def checked_tensor(
    batch: Mapping[str, Any],
    key: str,
    shape: tuple[int | None, ...],
    device: torch.device,
    dtype: torch.dtype | None = None,
) -> Tensor:
    """`batch[key]` as a tensor on `device`, after checking presence, shape (None matches any
    size), dtype and finiteness; a ValueError names the key otherwise. An expected float32
    accepts any float dtype (cast); uint8 images must be uint8, since a float image would be
    read on the wrong scale."""
    if key not in batch:
        raise ValueError(f"batch is missing {key!r} (has {sorted(map(str, batch))})")
    value = torch.as_tensor(batch[key])
    expected = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
    if value.ndim != len(shape) or any(
        s is not None and s != actual for s, actual in zip(shape, value.shape, strict=True)
    ):
        raise ValueError(f"{key!r} must have shape {expected}, got {tuple(value.shape)}")
    if dtype is not None:
        if dtype.is_floating_point and value.is_floating_point():
            value = value.to(dtype)
        elif value.dtype != dtype:
            raise ValueError(f"{key!r} must have dtype {dtype}, got {value.dtype}")
    if value.is_floating_point() and not torch.isfinite(value).all():
        raise ValueError(f"{key!r} contains NaN or infinite values")
    return value.to(device)
