"""Diffusion Policy (CNN-based, hybrid image observations) + tactile.

Chi et al., "Diffusion Policy", RSS 2023, with the paper's tactile protocol: per observation
step, each camera through its own ResNet18 (GroupNorm, spatial softmax), the normalized
state, and the tactile map through `TactileEncoder` are concatenated; the T steps
together are the U-Net's global (FiLM) condition.

`vision="efficientnet_lite0"` (`dp_effnet`) replaces the ResNets, trained from scratch, by
one frozen ImageNet EfficientNet-Lite0 read at its stride-16 map, with spatial-softmax
keypoints per camera on top: the stand-in for the ImageNet-pretrained ResNet18 the public
code offers, where no torchvision weights can be had. Frozen, its cells are computed once
per recorded frame (`tacvla.data.features`, shared with `tiny-effnet`); training reads those
(`keys.image_feature_key`), deployment the raw images. Cached cells cannot be randomly
cropped, so this variant trains without Diffusion Policy's crop augmentation.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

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
from tacvla.baselines.policy import CachedSpec, DiffusionBaseline, FrameSpec
from tacvla.baselines.vision import ImageEncoder, PretrainedCellsEncoder
from tacvla.model.configs import EFFICIENTNET_VISION
from tacvla.model.efficientnet_lite import EfficientNetLite0, load_efficientnet_lite0
from tacvla.model.preprocess import resize_with_pad


@dataclass(frozen=True)
class DiffusionPolicyConfig:
    """Defaults are the public CNN hybrid-image configuration (84 px input, 76 px crops)."""

    method: ClassVar[str] = "diffusion_policy"

    horizon: int = 16
    n_obs_steps: int = 2
    execute_steps: int = 8
    cameras: tuple[str, ...] = keys.CAMERAS
    # "efficientnet_lite0": the frozen pretrained tower; the image and crop sizes and the
    # ResNet width are then unused (it reads `EFFICIENTNET_VISION`'s 96 px, uncropped).
    vision: Literal["resnet18", "efficientnet_lite0"] = "resnet18"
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
# `dp_small` on the frozen ImageNet tower's cells, with 32 keypoints of its 112 channels.
CONFIGS["dp_effnet"] = dataclasses.replace(
    CONFIGS["dp_small"], vision="efficientnet_lite0", num_keypoints=32
)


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
        self.image_encoders = nn.ModuleDict()
        self.frozen_tower: EfficientNetLite0 | None = None
        if config.vision == "efficientnet_lite0":
            self.frozen_tower = load_efficientnet_lite0().requires_grad_(False)
            for camera in config.cameras:
                self.image_encoders[camera] = PretrainedCellsEncoder(
                    EFFICIENTNET_VISION.width, config.num_keypoints, config.image_feature_dim
                )
        else:  # one ResNet per camera, as the public code (share_rgb_model=False)
            for camera in config.cameras:
                self.image_encoders[camera] = ImageEncoder(
                    config.image_size,
                    config.crop_size,
                    config.resnet_width,
                    config.num_keypoints,
                    config.image_feature_dim,
                )
        self.tactile_encoder = TactileEncoder(config.tactile.channels, config.tactile.feature_dim)
        per_step = (
            len(config.cameras) * config.image_feature_dim
            + self.state_dim
            + config.tactile.feature_dim
        )
        self.cond_dim = config.n_obs_steps * per_step

    def train(self, mode: bool = True) -> ImageTactileEncoder:
        super().train(mode)
        if self.frozen_tower is not None:
            self.frozen_tower.eval()  # frozen: batch norm keeps the ImageNet statistics
        return self

    def frame_spec(self) -> FrameSpec:
        spec: FrameSpec = {keys.image_key(c): ((None, None, 3), torch.uint8) for c in self.cameras}
        spec[keys.STATE] = ((self.state_dim,), torch.float32)
        spec[keys.TACTILE] = (keys.TACTILE_SHAPE, torch.float32)
        return spec

    def cached_spec(self) -> CachedSpec:
        if self.frozen_tower is None:
            return {}
        cells = EFFICIENTNET_VISION.image_size // EFFICIENTNET_VISION.patch_size
        shape = (cells, cells, EFFICIENTNET_VISION.width)
        return {
            keys.image_key(c): (keys.image_feature_key(c), (shape, torch.float32))
            for c in self.cameras
        }

    def forward(self, observations: Mapping[str, Tensor]) -> Tensor:
        batch = observations[keys.STATE].shape[0]
        features = []
        for camera, encoder in self.image_encoders.items():
            features.append(encoder(self._camera_input(observations, camera)))
        tactile = self.tactile_normalizer(observations[keys.TACTILE])
        features.append(self.tactile_encoder(rearrange(tactile, "b t r c -> (b t) r c")))
        state = self.state_normalizer(observations[keys.STATE])
        features.append(rearrange(state, "b t s -> (b t) s"))
        per_step = torch.cat(features, dim=-1)  # (B*T, D)
        return rearrange(per_step, "(b t) d -> b (t d)", b=batch)

    def _camera_input(self, observations: Mapping[str, Tensor], camera: str) -> Tensor:
        # (B*T, 3, H, W) images in [-1, 1] for a ResNet; (B*T, C, h, w) frozen-tower cells,
        # cached or computed here from the frames exactly as the cache computes them.
        cached = observations.get(keys.image_feature_key(camera))
        if cached is not None:
            return rearrange(cached, "b t h w c -> (b t) c h w")
        frames = rearrange(observations[keys.image_key(camera)], "b t h w c -> (b t) h w c")
        if self.frozen_tower is None:
            return rearrange(frames.float() / 127.5 - 1.0, "n h w c -> n c h w")
        pixels = resize_with_pad(frames, EFFICIENTNET_VISION.image_size)
        with torch.no_grad():
            return self.frozen_tower.features(pixels, EFFICIENTNET_VISION.patch_size)


def build_diffusion_policy(
    config: str | DiffusionPolicyConfig,
    stats: Mapping[str, Mapping[str, Any]],
    **overrides: Any,
) -> DiffusionBaseline:
    """Diffusion Policy + tactile from a registry name (`dp_default`, `dp_small`, `dp_effnet`)
    or config, normalization `stats` ({key: {"min", "max", ...}} for action and state;
    tactile optional) and field overrides."""
    config = resolve_config(CONFIGS, config, overrides)
    action_dim = feature_size(stats, keys.ACTION)
    return DiffusionBaseline(
        config,
        stats,
        ImageTactileEncoder(config, stats),
        MinMaxNormalizer.from_stats(stats, keys.ACTION, (action_dim,)),
        action_dim,
    )
