"""Building, saving and loading TacVLA models.

`build_policy_model(config, stats, **overrides)` is what the training loop calls for the
methods `tacvla`, `no_gating` and `no_tactile` (they differ only in `tactile_mode`).
Checkpoints go through `tacvla.checkpoint` (safetensors + JSON, never pickle); the JSON holds
the config and the normalization statistics, so a checkpoint rebuilds on its own.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from tacvla.checkpoint import (
    CONFIG_FILE,
    CheckpointError,
    check_finite_stats,
    load_checkpoint,
    save_checkpoint,
)
from tacvla.config_fields import config_from_dict
from tacvla.model.configs import ModelConfig, VisionConfig, get_config
from tacvla.model.normalize import Stats
from tacvla.model.policy import TacVLAPolicyModel

if TYPE_CHECKING:  # the data package needs pyarrow, which the model extra does not install
    from tacvla.data.features import FrameEncoder

FORMAT = "tacvla-policy-v1"


def apply_overrides(config: ModelConfig, overrides: Mapping[str, Any]) -> ModelConfig:
    """`config` with `overrides` applied; nested fields by dotted name
    (`{"tactile_mode": "none", "tactile.contact_threshold": 30.0}`). All of them are applied
    at once, so fields that must agree (the backbone's and the expert's KV heads) can change
    together."""
    changes: dict[str, Any] = {}
    for name, value in overrides.items():
        head, _, rest = name.partition(".")
        if not hasattr(config, head):
            fields = [f.name for f in dataclasses.fields(config)]
            raise ValueError(f"override {name!r}: ModelConfig has no field {head!r}; got {fields}")
        if rest:
            inner = changes.get(head, getattr(config, head))
            if not dataclasses.is_dataclass(inner) or not hasattr(inner, rest):
                raise ValueError(f"override {name!r}: {head} has no field {rest!r}")
            value = dataclasses.replace(inner, **{rest: value})  # type: ignore[type-var]
        changes[head] = value
    if not changes:
        return config
    # Checked as a checkpoint's config.json is: `action_horizon=abc` is one line here, not a
    # TypeError deep inside the model; lists from JSON come back as tuples.
    return config_from_dict(ModelConfig, dataclasses.asdict(config.replace(**changes)), "override")


def build_policy_model(
    config: str | ModelConfig, stats: Stats, **overrides: Any
) -> TacVLAPolicyModel:
    """A freshly initialized model for `config` (a name from `configs.CONFIGS` or a config)."""
    base = get_config(config) if isinstance(config, str) else config
    return TacVLAPolicyModel(apply_overrides(base, overrides), stats)


def frame_encoder(vision: VisionConfig) -> FrameEncoder | None:
    """What `tacvla.data.features` caches per recorded frame for a frozen vision tower (the
    tower's cells after the model's own resizing), or None (SigLIP trains)."""
    if vision.encoder != "efficientnet_lite0":
        return None
    from tacvla.data.features import FrameEncoder
    from tacvla.model.backbone import FrozenCNNTower
    from tacvla.model.preprocess import resize_with_pad

    tower = FrozenCNNTower(vision).eval()
    resolution = vision.image_size

    def encode(frames: np.ndarray) -> np.ndarray:
        # A copy: the decoded frames may be a read-only memory map, which torch warns about.
        pixels = resize_with_pad(torch.from_numpy(np.array(frames)), resolution)
        return tower.features(pixels).numpy()  # (n, h, w, C)

    return FrameEncoder(f"efficientnet_lite0-{resolution}px", encode)


def config_to_dict(config: ModelConfig) -> dict[str, Any]:
    return dataclasses.asdict(config)


def save_pretrained(model: TacVLAPolicyModel, directory: str | Path) -> Path:
    """Write `model` (weights, normalization buffers, config, stats) to `directory`."""
    meta = {"format": FORMAT, "config": config_to_dict(model.config), "stats": model.stats}
    return save_checkpoint(directory, model.state_dict(), meta)


def load_pretrained(directory: str | Path, device: str = "cpu") -> TacVLAPolicyModel:
    """Rebuild the model saved by `save_pretrained` (strict: every tensor must match). The
    files are verified, the config checked field by field and the statistics checked finite
    first (`CheckpointError` / `ConfigError` name the file)."""
    tensors, meta = load_checkpoint(directory)
    source = Path(directory) / CONFIG_FILE
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise CheckpointError(f"{source}: expected a {FORMAT} checkpoint, got format {found!r}")
    config = config_from_dict(ModelConfig, meta.get("config"), f"{source}: config")
    check_finite_stats(meta.get("stats"), source)
    model = TacVLAPolicyModel(config, meta["stats"])
    model.load_state_dict(tensors, strict=True)
    return model.to(device).eval()
