"""The one data contract of the TacVLA model: every input reaches the network as an
`Observation`, validated when it is built.

Data format (B = batch, L = max prompt tokens, S = padded state dim):
    images[cam]       float32 (B, 3, R, R) in [-1, 1], resized to the config's resolution
    image_masks[cam]  bool    (B,)  False for an absent camera (its image is zeros)
    prompt_tokens     int64   (B, L) pi0.5 prompt (instruction + discretized state), padded
    prompt_mask       bool    (B, L) False on padding
    state             float32 (B, S) normalized and zero-padded proprioception
    tactile           float32 (B, 15, 8) the tactile map in raw sensor units (0-255 scale):
                      the contact detector needs absolute values; the model normalizes its
                      own copy for the tactile encoder
    contact           bool    (B,) or None: a caller-supplied contact flag that overrides
                      the detector (e.g. a hardware contact switch)

Actions are (B, H, A) tensors beside the observation, not inside it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from tacvla import keys


def check_finite(name: str, x: torch.Tensor) -> None:
    """Raise ValueError naming `name` if `x` holds NaN or inf."""
    if not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).sum())
        raise ValueError(f"{name}: expected finite values, got {bad} NaN/inf entries")


def _check(name: str, x: torch.Tensor, shape: tuple[int | None, ...], dtype: torch.dtype) -> None:
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.dtype != dtype:
        raise ValueError(f"{name}: expected dtype {dtype}, got {x.dtype}")
    ok = x.ndim == len(shape) and all(
        e is None or e == s for e, s in zip(shape, x.shape, strict=True)
    )
    if not ok:
        want = "(" + ", ".join("?" if e is None else str(e) for e in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {tuple(x.shape)}")


@dataclass(frozen=True)
class Observation:
    """Validated model inputs for a batch; see the module docstring for the format."""

    images: dict[str, torch.Tensor]
    image_masks: dict[str, torch.Tensor]
    prompt_tokens: torch.Tensor
    prompt_mask: torch.Tensor
    state: torch.Tensor
    tactile: torch.Tensor
    contact: torch.Tensor | None = None
    # Cameras given as cached frozen-tower cells (B, h, w, C) instead of images.
    image_features: dict[str, torch.Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _check("prompt_tokens", self.prompt_tokens, (None, None), torch.int64)
        batch, length = self.prompt_tokens.shape
        _check("prompt_mask", self.prompt_mask, (batch, length), torch.bool)
        _check("state", self.state, (batch, None), torch.float32)
        check_finite(keys.STATE, self.state)
        _check(keys.TACTILE, self.tactile, (batch, *keys.TACTILE_SHAPE), torch.float32)
        # A NaN taxel would pass through the tactile encoder (and 0 * NaN is NaN, so even a
        # closed gate would not stop it): refuse it here.
        check_finite(keys.TACTILE, self.tactile)
        if self.contact is not None:
            _check("contact", self.contact, (batch,), torch.bool)
        if set(self.images) | set(self.image_features) != set(self.image_masks):
            raise ValueError(
                f"image_masks: expected the cameras of images {sorted(self.images)} and "
                f"image features {sorted(self.image_features)}, got {sorted(self.image_masks)}"
            )
        for cam, cells in self.image_features.items():
            name = keys.image_feature_key(cam)
            _check(name, cells, (batch, None, None, None), torch.float32)
            check_finite(name, cells)
        for cam, image in self.images.items():
            name = keys.image_key(cam)
            _check(name, image, (batch, 3, None, None), torch.float32)
            check_finite(name, image)
            _check(f"{name} mask", self.image_masks[cam], (batch,), torch.bool)

    @property
    def batch_size(self) -> int:
        return int(self.prompt_tokens.shape[0])

    def require_cameras(self, cameras: tuple[str, ...], resolution: int) -> None:
        """Raise ValueError if a camera the model expects is missing or has the wrong size."""
        for cam in cameras:
            if cam in self.image_features:
                continue  # cells of the frozen tower; their shape is the tower's to check
            if cam not in self.images:
                raise ValueError(
                    f"{keys.image_key(cam)}: missing camera; expected cameras {list(cameras)}, "
                    f"got {sorted(self.images)}"
                )
            size = tuple(self.images[cam].shape[-2:])
            if size != (resolution, resolution):
                raise ValueError(
                    f"{keys.image_key(cam)}: expected resolution {(resolution, resolution)}, "
                    f"got {size}"
                )

    def to(self, device: torch.device | str) -> Observation:
        """The same observation on `device`."""
        return Observation(
            images={c: x.to(device) for c, x in self.images.items()},
            image_masks={c: m.to(device) for c, m in self.image_masks.items()},
            prompt_tokens=self.prompt_tokens.to(device),
            prompt_mask=self.prompt_mask.to(device),
            state=self.state.to(device),
            tactile=self.tactile.to(device),
            contact=None if self.contact is None else self.contact.to(device),
            image_features={c: x.to(device) for c, x in self.image_features.items()},
        )
