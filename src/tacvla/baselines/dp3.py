"""3D Diffusion Policy (DP3) + tactile.

Ze et al., "3D Diffusion Policy", RSS 2024, with the paper's tactile protocol: per
observation step, the point cloud through DP3's point encoder (64-d), the normalized
state through DP3's state MLP (64, 64) and the tactile map through the same
`TactileEncoder` as Diffusion Policy are concatenated into the U-Net's global condition.
Point clouds arrive precomputed (depth -> cloud -> farthest point sampling in the simulator).
"""

from __future__ import annotations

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
from tacvla.baselines.encoders import PointCloudEncoder, TactileEncoder, mlp
from tacvla.baselines.normalize import MinMaxNormalizer, feature_size
from tacvla.baselines.policy import CachedSpec, DiffusionBaseline, FrameSpec

# DP3's public scheduler: DDIM, 100 train / 10 inference steps, predicting the clean sample.
DP3_NOISE = NoiseConfig(scheduler="ddim", inference_steps=10, prediction_type="sample")


@dataclass(frozen=True)
class DP3Config:
    """Defaults are DP3's public `dp3.yaml` (U-Net [512, 1024, 2048], step embedding 128)."""

    method: ClassVar[str] = "dp3"

    horizon: int = 16
    n_obs_steps: int = 2
    execute_steps: int = 8
    num_points: int = 512
    point_hidden: tuple[int, ...] = (64, 128, 256)
    point_feature_dim: int = 64
    state_hidden: tuple[int, ...] = (64, 64)
    tactile: TactileConfig = field(default_factory=TactileConfig)
    unet: UnetConfig = field(default_factory=UnetConfig)
    noise: NoiseConfig = DP3_NOISE
    # What describes the scene: the point cloud (DP3), or, as a diagnostic only (the
    # `dp3_privileged` method, rung 1 of `results/diagnosis/`), the simulator's object pose
    # (`keys.ENVIRONMENT_STATE`) through an MLP to the point feature's width.
    scene: Literal["point_cloud", "object_pose"] = "point_cloud"


CONFIGS: dict[str, DP3Config] = {
    "dp3_default": DP3Config(),
    # The point and state encoders are already small; only the U-Net shrinks for the CPU.
    "dp3_small": DP3Config(
        tactile=TactileConfig(channels=8, feature_dim=32),
        unet=UnetConfig(down_dims=(64, 128, 256), step_embed_dim=64),
    ),
}


class PointTactileEncoder(nn.Module):
    """Point cloud (or object pose) + state + tactile, (B, T, ...) raw -> (B, T * per-step
    features)."""

    def __init__(self, config: DP3Config, stats: Mapping[str, Mapping[str, Any]]) -> None:
        super().__init__()
        self.state_dim = feature_size(stats, keys.STATE)
        self.state_normalizer = MinMaxNormalizer.from_stats(stats, keys.STATE, (self.state_dim,))
        self.tactile_normalizer = MinMaxNormalizer.scalar_from_stats(
            stats, keys.TACTILE, config.tactile.default_range
        )
        if config.scene == "object_pose":
            self.scene_key = keys.ENVIRONMENT_STATE
            self.scene_shape: tuple[int, ...] = (feature_size(stats, self.scene_key),)
            self.pose_normalizer = MinMaxNormalizer.from_stats(
                stats, self.scene_key, self.scene_shape
            )
            self.pose_encoder = mlp(
                self.scene_shape[0], (*config.state_hidden, config.point_feature_dim)
            )
        else:
            self.scene_key, self.scene_shape = keys.POINT_CLOUD, (config.num_points, 3)
            # DP3 normalizes x, y, z by their limits over the data (dataset stats per point
            # are enveloped per axis); without cloud stats it keeps metres (the world-frame
            # workspace is about a metre across).
            if keys.POINT_CLOUD in stats:
                self.point_normalizer = MinMaxNormalizer.envelope_from_stats(
                    stats, keys.POINT_CLOUD, 3
                )
            else:
                self.point_normalizer = MinMaxNormalizer(torch.full((3,), -1.0), torch.ones(3))
            self.point_encoder = PointCloudEncoder(config.point_hidden, config.point_feature_dim)
        self.state_encoder = mlp(self.state_dim, config.state_hidden)
        self.tactile_encoder = TactileEncoder(config.tactile.channels, config.tactile.feature_dim)
        per_step = config.point_feature_dim + config.state_hidden[-1] + config.tactile.feature_dim
        self.cond_dim = config.n_obs_steps * per_step

    def cached_spec(self) -> CachedSpec:
        return {}  # no frozen tower: every input is read as recorded

    def frame_spec(self) -> FrameSpec:
        return {
            self.scene_key: (self.scene_shape, torch.float32),
            keys.STATE: ((self.state_dim,), torch.float32),
            keys.TACTILE: (keys.TACTILE_SHAPE, torch.float32),
        }

    def forward(self, observations: Mapping[str, Tensor]) -> Tensor:
        batch = observations[keys.STATE].shape[0]
        state = self.state_normalizer(observations[keys.STATE])
        tactile = self.tactile_normalizer(observations[keys.TACTILE])
        if self.scene_key == keys.POINT_CLOUD:
            points = self.point_normalizer(observations[keys.POINT_CLOUD])
            scene = self.point_encoder(rearrange(points, "b t n xyz -> (b t) n xyz"))
        else:
            pose = self.pose_normalizer(observations[keys.ENVIRONMENT_STATE])
            scene = self.pose_encoder(rearrange(pose, "b t e -> (b t) e"))
        per_step = torch.cat(
            [
                scene,
                self.state_encoder(rearrange(state, "b t s -> (b t) s")),
                self.tactile_encoder(rearrange(tactile, "b t r c -> (b t) r c")),
            ],
            dim=-1,
        )  # (B*T, D)
        return rearrange(per_step, "(b t) d -> b (t d)", b=batch)


def build_dp3(
    config: str | DP3Config, stats: Mapping[str, Mapping[str, Any]], **overrides: Any
) -> DiffusionBaseline:
    """DP3 + tactile from a registry name (`dp3_default`, `dp3_small`) or config,
    normalization `stats` (action and state required; tactile and point cloud optional)
    and field overrides."""
    config = resolve_config(CONFIGS, config, overrides)
    action_dim = feature_size(stats, keys.ACTION)
    return DiffusionBaseline(
        config,
        stats,
        PointTactileEncoder(config, stats),
        MinMaxNormalizer.from_stats(stats, keys.ACTION, (action_dim,)),
        action_dim,
    )
