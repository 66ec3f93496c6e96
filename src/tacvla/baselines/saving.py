"""Saving and loading the baselines through `tacvla.checkpoint` (safetensors + JSON).

config.json holds {"method", "config" (the frozen dataclass as a dict), "stats" (the
normalization entries the model was built from)}; the weights, normalization buffers
included, are in model.safetensors.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tacvla.baselines.diffusion_policy import DiffusionPolicyConfig, build_diffusion_policy
from tacvla.baselines.dp3 import DP3Config, build_dp3
from tacvla.baselines.policy import DiffusionBaseline
from tacvla.checkpoint import (
    CONFIG_FILE,
    CheckpointError,
    check_finite_stats,
    load_checkpoint,
    save_checkpoint,
)
from tacvla.config_fields import config_from_dict

# method name -> (config class, builder)
_METHODS: dict[str, tuple[type, Callable[..., DiffusionBaseline]]] = {
    DiffusionPolicyConfig.method: (DiffusionPolicyConfig, build_diffusion_policy),
    DP3Config.method: (DP3Config, build_dp3),
}


def save_baseline(model: DiffusionBaseline, directory: str | Path) -> Path:
    """Write `model` to `directory` atomically; returns the directory."""
    config = model.config
    fields = dataclasses.asdict(config)  # type: ignore[call-overload]
    payload = {"method": config.method, "config": fields, "stats": model.stats}
    return save_checkpoint(directory, model.state_dict(), payload)


def load_baseline(directory: str | Path) -> DiffusionBaseline:
    """Rebuild a model written by `save_baseline`, in eval mode."""
    tensors, payload = load_checkpoint(directory)
    source = Path(directory) / CONFIG_FILE
    method = payload.get("method") if isinstance(payload, dict) else None
    if method not in _METHODS:
        raise CheckpointError(f"{source} holds method {method!r}, not one of {sorted(_METHODS)}")
    config_class, build = _METHODS[method]
    fields = payload.get("config")
    if isinstance(fields, dict):
        # Policies exported before the unread `training` defaults were dropped still load.
        fields = {name: value for name, value in fields.items() if name != "training"}
    config: Any = config_from_dict(config_class, fields, f"{source}: config")
    check_finite_stats(payload.get("stats"), source)
    model = build(config, payload["stats"])
    model.load_state_dict(tensors, strict=True)
    return model.eval()
