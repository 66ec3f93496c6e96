"""Diffusion Policy (CNN-based, hybrid image observations) + tactile.

Chi et al., "Diffusion Policy", RSS 2023, with the paper's tactile protocol: per observation
step, each camera through its own ResNet18 (GroupNorm, spatial softmax), the normalized
state, and the tactile map through `TactileEncoder` are concatenated; the T steps
together are the U-Net's global (FiLM) condition.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from einops import rearrange
from torch import Tensor, nn

from tacvla import keys
from tacvla.baselines.config import (
    NoiseConfig,
    TactileConfig,
    UnetConfig,
    resolve_config,
)
from tacvla.baselines.encoders import TactileEncoder
from tacvla.baselines.normalize import MinMaxNormalizer, feature_size
from tacvla.baselines.policy import DiffusionBaseline, FrameSpec
from tacvla.baselines.vision import ImageEncoder


@dataclass(frozen=True)
class DiffusionPolicyConfig:
    """Defaults are the public CNN hybrid-image configuration (84 px input, 76 px crops)."""

    method: ClassVar[str] = "diffusion_policy"

    horizon: int = 16
    n_obs_steps: int = 2
    execute_steps: int = 8
    cameras: tuple[str, ...] = keys.CAMERAS
    image_size: int = 84  # frames are resized to this square size (no-op when equal)...
    crop_size: int = 76  # ...then cropped (random in training, centred in eval)
    resnet_width: int = 64
    num_keypoints: int = 32
    image_feature_dim: int = 64
    tactile: TactileConfig = field(default_factory=TactileConfig)
    unet: UnetConfig = field(default_factory=UnetConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)


CONFIGS: dict[str, DiffusionPolicyConfig] = {
    "dp_default": DiffusionPolicyConfig(),
    # Sized for a 2-core CPU: narrow ResNet (width 16), 64 px crops of 72 px frames,
    # a U-Net a 64th the width of the public one.
    "dp_small": DiffusionPolicyConfig(
        image_size=72,
        crop_size=64,
        resnet_width=16,
        num_keypoints=16,
        image_feature_dim=32,
        tactile=TactileConfig(channels=8, feature_dim=32),
        unet=UnetConfig(down_dims=(64, 128, 256), step_embed_dim=64),
    ),
}


class ImageTactileEncoder(nn.Module):
    """Cameras + state + tactile, (B, T, ...) raw -> (B, T * per-step features)."""

    def __init__(self, config: DiffusionPolicyConfig, stats: Mapping[str, Mapping[str, Any]]):
        super().__init__()
        self.cameras = config.cameras
        self.state_dim = feature_size(stats, keys.STATE)
        self.state_normalizer = MinMaxNormalizer.from_stats(stats, keys.STATE, (self.state_dim,))
        self.tactile_normalizer = MinMaxNormalizer.scalar_from_stats(
            stats, keys.TACTILE, config.tactile.default_range
        )
        # one ResNet per camera, as the public code (share_rgb_model=False)
        self.image_encoders = nn.ModuleDict(
            {
                camera: ImageEncoder(
                    config.image_size,
                    config.crop_size,
                    config.resnet_width,
                    config.num_keypoints,
                    config.image_feature_dim,
                )
                for camera in config.cameras
            }
        )
        self.tactile_encoder = TactileEncoder(config.tactile.channels, config.tactile.feature_dim)
        per_step = (
            len(config.cameras) * config.image_feature_dim
            + self.state_dim
            + config.tactile.feature_dim
        )
        self.cond_dim = config.n_obs_steps * per_step

    def frame_spec(self) -> FrameSpec:
        spec: FrameSpec = {keys.image_key(c): ((None, None, 3), torch.uint8) for c in self.cameras}
        spec[keys.STATE] = ((self.state_dim,), torch.float32)
        spec[keys.TACTILE] = (keys.TACTILE_SHAPE, torch.float32)
        return spec

    def forward(self, observations: Mapping[str, Tensor]) -> Tensor:
        batch = observations[keys.STATE].shape[0]
        features = []
        for camera, encoder in self.image_encoders.items():
            images = observations[keys.image_key(camera)].float() / 127.5 - 1.0  # [-1, 1]
            features.append(encoder(rearrange(images, "b t h w c -> (b t) c h w")))
        tactile = self.tactile_normalizer(observations[keys.TACTILE])
        features.append(self.tactile_encoder(rearrange(tactile, "b t r c -> (b t) r c")))
        state = self.state_normalizer(observations[keys.STATE])
        features.append(rearrange(state, "b t s -> (b t) s"))
        per_step = torch.cat(features, dim=-1)  # (B*T, D)
        return rearrange(per_step, "(b t) d -> b (t d)", b=batch)


def build_diffusion_policy(
    config: str | DiffusionPolicyConfig,
    stats: Mapping[str, Mapping[str, Any]],
    **overrides: Any,
) -> DiffusionBaseline:
    """Diffusion Policy + tactile from a registry name (`dp_default`, `dp_small`) or config,
    normalization `stats` ({key: {"min", "max", ...}} for action and state; tactile
    optional) and field overrides."""
    config = resolve_config(CONFIGS, config, overrides)
    action_dim = feature_size(stats, keys.ACTION)
    return DiffusionBaseline(
        config,
        stats,
        ImageTactileEncoder(config, stats),
        MinMaxNormalizer.from_stats(stats, keys.ACTION, (action_dim,)),
        action_dim,
    )
