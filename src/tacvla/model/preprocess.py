"""Raw batches (the dataset reader's, the simulator's, a robot's) -> `Observation`.

Images are resized with padding to the config's square resolution and scaled to [-1, 1];
an absent camera becomes a zero image with mask False. The state is normalized (with the
privileged object pose appended in the diagnostic `privileged_state` mode), written into
the prompt when `state_input == "prompt"` (pi0.5 discretizes the normalized, unpadded
state) and zero-padded. The
tactile map stays in raw sensor units: the contact detector needs absolute values.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from tacvla import keys
from tacvla.model.configs import ModelConfig
from tacvla.model.normalize import Normalizer
from tacvla.model.observation import Observation, check_finite
from tacvla.model.tokenizer import PromptTokenizer


def as_tensor(batch: Mapping[str, Any], key: str, device: torch.device) -> torch.Tensor:
    """batch[key] as a tensor on `device`; ValueError naming the key if it is missing."""
    if key not in batch:
        raise ValueError(f"{key}: missing from the batch; got keys {sorted(batch)}")
    value = batch[key]
    tensor = value if isinstance(value, torch.Tensor) else torch.from_numpy(np.asarray(value))
    return tensor.to(device)


def resize_with_pad(images: torch.Tensor, resolution: int) -> torch.Tensor:
    """(B, H, W, 3) uint8 -> (B, 3, R, R) float32 in [-1, 1], aspect ratio kept, padded
    with black (openpi: image_tools.resize_with_pad, its sizes and padding).

    Bilinear *with* antialiasing, as the pipeline pi05_base was trained with: openpi's JAX
    `resize_with_pad` calls `jax.image.resize`, which antialiases when downsampling by
    default, and robots send images that `openpi_client.image_tools.resize_with_pad` already
    resized with PIL's bilinear filter, which antialiases too. openpi's PyTorch port
    (`resize_with_pad_torch`) and LeRobot's pi0.5 preprocessing call `F.interpolate` without
    antialiasing; we do not follow them there.
    """
    pixels = images.permute(0, 3, 1, 2).float() / 127.5 - 1.0  # (B, 3, H, W)
    height, width = pixels.shape[-2:]
    ratio = max(height / resolution, width / resolution)
    new_h, new_w = max(1, int(height / ratio)), max(1, int(width / ratio))  # openpi floors
    if (new_h, new_w) != (height, width):
        pixels = F.interpolate(
            pixels, size=(new_h, new_w), mode="bilinear", align_corners=False, antialias=True
        )
    pad_h, pad_w = resolution - new_h, resolution - new_w
    padding = (pad_w // 2, pad_w - pad_w // 2, pad_h // 2, pad_h - pad_h // 2)
    return F.pad(pixels, padding, value=-1.0).clamp(-1.0, 1.0)


def pad_last(x: torch.Tensor, size: int) -> torch.Tensor:
    """Zero-pad the last axis of `x` to `size`."""
    return F.pad(x, (0, size - x.shape[-1]))


def prepare_images(
    batch: Mapping[str, Any], config: ModelConfig, batch_size: int, device: torch.device
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """Each configured camera -> ((B, 3, R, R) image, (B,) mask), or its cached frozen-tower
    cells (B, h, w, C) where the batch carries `keys.image_feature_key(cam)` instead."""
    resolution = config.vision.image_size
    images, masks, features = {}, {}, {}
    for cam in config.cameras:
        if keys.image_feature_key(cam) in batch:
            features[cam] = as_tensor(batch, keys.image_feature_key(cam), device).float()
            masks[cam] = torch.ones(batch_size, dtype=torch.bool, device=device)
            continue
        key = keys.image_key(cam)
        if key not in batch:
            images[cam] = torch.zeros(batch_size, 3, resolution, resolution, device=device)
            masks[cam] = torch.zeros(batch_size, dtype=torch.bool, device=device)
            continue
        raw = as_tensor(batch, key, device)
        if raw.dtype != torch.uint8 or raw.ndim != 4 or raw.shape[0] != batch_size:
            raise ValueError(
                f"{key}: expected uint8 (B={batch_size}, H, W, 3), got {raw.dtype} "
                f"{tuple(raw.shape)}"
            )
        if raw.shape[-1] != 3:
            raise ValueError(
                f"{key}: expected 3 channels last (B, H, W, 3), got {tuple(raw.shape)}"
            )
        images[cam] = resize_with_pad(raw, resolution)
        masks[cam] = torch.ones(batch_size, dtype=torch.bool, device=device)
    return images, masks, features


def _normalized(
    batch: Mapping[str, Any], key: str, normalizer: Normalizer, batch_size: int
) -> torch.Tensor:
    """batch[key] (B, D), checked against the statistics' dimension and finite, normalized."""
    values = as_tensor(batch, key, normalizer.offset.device).float()
    if values.shape != (batch_size, normalizer.dim):
        raise ValueError(
            f"{key}: expected shape ({batch_size}, {normalizer.dim}) "
            f"(the dimension of the normalization stats), got {tuple(values.shape)}"
        )
    check_finite(key, values)
    return normalizer.normalize(values)


def make_observation(
    batch: Mapping[str, Any],
    config: ModelConfig,
    tokenizer: PromptTokenizer,
    state_normalizer: Normalizer,
    contact: torch.Tensor | None = None,
    environment_normalizer: Normalizer | None = None,
) -> Observation:
    """Build the validated `Observation` of a raw batch (see the module docstring).

    batch: `keys.PROMPT` list[str] (B), `keys.STATE` (B, S), `keys.TACTILE` (B, 15, 8)
    (optional in tactile mode "none"), camera images uint8 (B, H, W, 3), and
    `keys.ENVIRONMENT_STATE` (B, E) when `environment_normalizer` is given.
    contact: optional (B,) bool that overrides the contact detector.
    """
    device = state_normalizer.offset.device
    if keys.PROMPT not in batch:
        raise ValueError(f"{keys.PROMPT}: missing from the batch; got keys {sorted(batch)}")
    prompts = batch[keys.PROMPT]
    prompts = [prompts] if isinstance(prompts, str) else list(prompts)
    batch_size = len(prompts)

    state = _normalized(batch, keys.STATE, state_normalizer, batch_size)  # (B, S)
    if environment_normalizer is not None:
        pose = _normalized(batch, keys.ENVIRONMENT_STATE, environment_normalizer, batch_size)
        state = torch.cat([state, pose], dim=-1)  # (B, S + E)
    prompt_state = state.detach().cpu().numpy() if config.state_input == "prompt" else None
    ids, prompt_mask = tokenizer.tokenize(prompts, prompt_state, config.max_prompt_len)

    if keys.TACTILE in batch:
        tactile = as_tensor(batch, keys.TACTILE, device)
    elif config.tactile_mode == "none":
        tactile = torch.zeros(batch_size, *keys.TACTILE_SHAPE, device=device)
    else:
        raise ValueError(
            f"{keys.TACTILE}: missing from the batch (tactile_mode={config.tactile_mode!r} "
            f"needs a {keys.TACTILE_SHAPE} map per sample); got keys {sorted(batch)}"
        )

    images, image_masks, image_features = prepare_images(batch, config, batch_size, device)
    observation = Observation(
        images=images,
        image_masks=image_masks,
        prompt_tokens=torch.from_numpy(ids).to(device),
        prompt_mask=torch.from_numpy(prompt_mask).to(device),
        state=pad_last(state, config.max_state_dim),
        tactile=tactile,
        contact=contact,
        image_features=image_features,
    )
    observation.require_cameras(config.cameras, config.vision.image_size)
    return observation
