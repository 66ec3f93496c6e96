"""Fake stats, raw batches and tiny model sizes shared by the baseline tests."""

from __future__ import annotations

from typing import Any

import torch

from tacvla import keys
from tacvla.baselines import DiffusionBaseline, build_diffusion_policy, build_dp3
from tacvla.baselines.config import NoiseConfig, TactileConfig, UnetConfig

STATE_DIM, ACTION_DIM = 5, 4
HORIZON, N_OBS = 16, 2
IMAGE_SIZE, NUM_POINTS = 40, 64
# Deliberately asymmetric bounds (and one constant action dimension) so that a wrong
# normalization shows up as out-of-range actions.
ACTION_MIN = [-1.0, 0.0, 10.0, 0.25]
ACTION_MAX = [1.0, 2.0, 30.0, 0.25]

_TINY_UNET = UnetConfig(down_dims=(32, 64), step_embed_dim=32)
_TINY_TACTILE = TactileConfig(channels=4, feature_dim=16)
TINY: dict[str, dict[str, Any]] = {
    "diffusion_policy": dict(
        image_size=32,
        crop_size=28,
        resnet_width=8,
        num_keypoints=8,
        image_feature_dim=16,
        tactile=_TINY_TACTILE,
        unet=_TINY_UNET,
        noise=NoiseConfig(inference_steps=20),  # DDPM, strided: 5x faster tests
    ),
    "dp3": dict(
        num_points=NUM_POINTS,
        point_hidden=(16, 32),
        point_feature_dim=16,
        state_hidden=(16, 16),
        tactile=_TINY_TACTILE,
        unet=_TINY_UNET,
    ),
}
METHODS = tuple(TINY)


def fake_stats() -> dict[str, dict[str, list[float]]]:
    return {
        keys.STATE: {"min": [-1.0, 0.0, 0.5, -3.0, 2.0], "max": [1.0, 1.0, 0.5, 3.0, 4.0]},
        keys.ACTION: {"min": ACTION_MIN, "max": ACTION_MAX},
        keys.TACTILE: {"min": [0.0] * 120, "max": [200.0] * 120},
        keys.POINT_CLOUD: {"min": [-0.5, -0.5, 0.0], "max": [0.5, 0.5, 0.8]},
    }


def build_tiny(method: str, **overrides: Any) -> DiffusionBaseline:
    build = build_diffusion_policy if method == "diffusion_policy" else build_dp3
    config = "dp_small" if method == "diffusion_policy" else "dp3_small"
    return build(config, fake_stats(), **{**TINY[method], **overrides})


def fake_frame(seed: int = 0) -> dict[str, Any]:
    """One raw observation (no batch axis) as numpy, as a simulator or robot sends it."""
    g = torch.Generator().manual_seed(seed)
    frame: dict[str, Any] = {
        keys.image_key(c): torch.randint(0, 256, (IMAGE_SIZE, IMAGE_SIZE, 3), generator=g)
        .to(torch.uint8)
        .numpy()
        for c in keys.CAMERAS
    }
    frame[keys.STATE] = (torch.rand(STATE_DIM, generator=g) * 2 - 1).numpy()
    frame[keys.TACTILE] = (torch.rand(*keys.TACTILE_SHAPE, generator=g) * 200).numpy()
    frame[keys.POINT_CLOUD] = (torch.rand(NUM_POINTS, 3, generator=g) - 0.5).numpy()
    frame[keys.PROMPT] = "Press the clip and pull the object out, then place it in the bowl."
    return frame


def fake_batch(batch_size: int = 4, seed: int = 0) -> dict[str, Any]:
    """A raw training batch as the dataset's collate produces it."""
    g = torch.Generator().manual_seed(seed)
    shape = (batch_size, N_OBS)
    batch: dict[str, Any] = {
        keys.image_key(c): torch.randint(
            0, 256, (*shape, IMAGE_SIZE, IMAGE_SIZE, 3), generator=g
        ).to(torch.uint8)
        for c in keys.CAMERAS
    }
    batch[keys.STATE] = torch.rand(*shape, STATE_DIM, generator=g) * 2 - 1
    batch[keys.TACTILE] = torch.rand(*shape, *keys.TACTILE_SHAPE, generator=g) * 200
    batch[keys.POINT_CLOUD] = torch.rand(*shape, NUM_POINTS, 3, generator=g) - 0.5
    low, high = torch.tensor(ACTION_MIN), torch.tensor(ACTION_MAX)
    batch[keys.ACTION] = low + (high - low) * torch.rand(
        batch_size, HORIZON, ACTION_DIM, generator=g
    )
    batch[keys.ACTION_IS_PAD] = torch.zeros(batch_size, HORIZON, dtype=torch.bool)
    batch[keys.PROMPT] = ["prompt"] * batch_size
    return batch
