"""Fake statistics, raw batches and observations derived from a config, for tests, the
latency benchmark and `--random-init` serving. Nothing here reads files."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from tacvla import keys
from tacvla.model.configs import ModelConfig
from tacvla.model.observation import Observation

FAKE_PROMPT = "Disassemble the object from the shaft and place it in the bowl."


def fake_stats(state_dim: int = 8, action_dim: int = 7) -> dict[str, dict[str, list[Any]]]:
    """LeRobot-style stats: state and action in [-1, 1]-ish, tactile on the 0-255 scale."""

    def feature(shape: tuple[int, ...], low: float, high: float) -> dict[str, list[Any]]:
        full = np.ones(shape)
        mid, half = (low + high) / 2, (high - low) / 2
        return {
            "mean": (full * mid).tolist(), "std": (full * half / 2).tolist(),
            "min": (full * low).tolist(), "max": (full * high).tolist(),
            "q01": (full * low).tolist(), "q99": (full * high).tolist(),
        }  # fmt: skip

    return {
        keys.STATE: feature((state_dim,), -1.0, 1.0),
        keys.ACTION: feature((action_dim,), -1.0, 1.0),
        keys.TACTILE: feature(keys.TACTILE_SHAPE, 0.0, 255.0),
    }


def fake_batch(
    config: ModelConfig,
    batch_size: int,
    state_dim: int = 8,
    action_dim: int = 7,
    image_size: int = 48,
    touching: bool = False,
    seed: int = 0,
) -> dict[str, Any]:
    """A raw batch as the dataset reader yields it; `touching` presses a 4 x 4 patch hard
    enough to close the contact rule of `config`."""
    gen = torch.Generator().manual_seed(seed)
    batch: dict[str, Any] = {
        keys.image_key(cam): torch.randint(
            0, 256, (batch_size, image_size, image_size, 3), dtype=torch.uint8, generator=gen
        )
        for cam in config.cameras
    }
    threshold = config.tactile.contact_threshold
    tactile = torch.rand(batch_size, *keys.TACTILE_SHAPE, generator=gen) * threshold * 0.5
    if touching:
        tactile[:, 5:9, 2:6] = threshold * 2 + 100 * torch.rand(batch_size, 4, 4, generator=gen)
    batch[keys.TACTILE] = tactile
    batch[keys.STATE] = torch.rand(batch_size, state_dim, generator=gen) * 2 - 1
    batch[keys.ACTION] = torch.rand(
        batch_size, config.action_horizon, action_dim, generator=gen
    ) * 2 - 1  # fmt: skip
    batch[keys.ACTION_IS_PAD] = torch.zeros(batch_size, config.action_horizon, dtype=torch.bool)
    batch[keys.PROMPT] = [FAKE_PROMPT] * batch_size
    return batch


def fake_observation(config: ModelConfig, batch_size: int, seed: int = 0) -> Observation:
    """A valid `Observation` for `config` without any tokenizer or stats."""
    gen = torch.Generator().manual_seed(seed)
    resolution = config.vision.image_size
    length = config.max_prompt_len
    prompt_mask = torch.arange(length)[None].expand(batch_size, -1) < length // 2
    return Observation(
        images={
            cam: torch.rand(batch_size, 3, resolution, resolution, generator=gen) * 2 - 1
            for cam in config.cameras
        },
        image_masks={cam: torch.ones(batch_size, dtype=torch.bool) for cam in config.cameras},
        prompt_tokens=torch.randint(0, config.vocab_size, (batch_size, length), generator=gen),
        prompt_mask=prompt_mask.clone(),
        state=torch.rand(batch_size, config.max_state_dim, generator=gen) * 2 - 1,
        tactile=torch.rand(batch_size, *keys.TACTILE_SHAPE, generator=gen) * 255,
    )
