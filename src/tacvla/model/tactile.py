"""Tactile tokenizer and contact detector (paper, section III-B).

`TactileEncoder`: a lightweight MLP maps the (normalized) 15 x 8 map to 36 tokens of the
backbone width, and fixed 2D sine-cosine positional embeddings on a 6 x 6 token grid keep
the spatial layout. `ContactDetector` decides contact on the *raw* map (a per-frame
normalization would destroy absolute force): contact when more than `min_count` taxels exceed
`threshold` (`tacvla.contact_rule.ContactRule`, whose values come from the training data's
pad). `ContactDebouncer` optionally holds the flag across frames at inference.
"""

from __future__ import annotations

import torch
from einops import rearrange
from torch import nn

from tacvla import keys
from tacvla.contact_rule import ContactRule


def sincos_2d(rows: int, cols: int, dim: int) -> torch.Tensor:
    """(rows * cols, dim) fixed 2D sin-cos embedding: half the channels encode the row, half
    the column (MAE-style), frequencies 1 / 10000^(k / (dim / 4))."""
    if dim % 4:
        raise ValueError(f"sincos_2d: dim must be a multiple of 4, got {dim}")
    quarter = dim // 4
    freqs = 1.0 / 10_000 ** (torch.arange(quarter, dtype=torch.float64) / quarter)
    r, c = torch.meshgrid(
        torch.arange(rows, dtype=torch.float64),
        torch.arange(cols, dtype=torch.float64),
        indexing="ij",
    )

    def axis(pos: torch.Tensor) -> torch.Tensor:
        angles = pos.reshape(-1, 1) * freqs  # (N, dim/4)
        return torch.cat([angles.sin(), angles.cos()], dim=-1)  # (N, dim/2)

    return torch.cat([axis(r), axis(c)], dim=-1).float()


def shift_rows(tactile: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """(B, R, C) pad images, image b moved `shift[b]` whole rows down (up if negative) along
    the finger, zero-filled: rows pushed off the pad are dropped, never wrapped."""
    batch, rows, cols = tactile.shape
    source = torch.arange(rows, device=tactile.device) - shift.reshape(batch, 1)  # (B, R)
    inside = ((source >= 0) & (source < rows)).to(tactile.dtype)
    index = source.clamp(0, rows - 1)[:, :, None].expand(batch, rows, cols)
    return tactile.gather(1, index) * inside[:, :, None]


class TactileEncoder(nn.Module):
    """(B, 15, 8) normalized tactile map -> (B, 36, width) tactile tokens.

    The MLP sees the whole map (every token may depend on every taxel) and emits 36 small
    token vectors, projected to the backbone width; a fixed (untrained) 2D sin-cos embedding
    of each token's grid cell is added.
    """

    def __init__(
        self,
        width: int,
        num_tokens: int = 36,
        token_grid: tuple[int, int] = (6, 6),
        hidden_dim: int = 256,
        token_dim: int = 64,
    ) -> None:
        super().__init__()
        rows, cols = keys.TACTILE_SHAPE
        self.num_tokens = num_tokens
        self.mlp = nn.Sequential(
            nn.Linear(rows * cols, hidden_dim),
            nn.GELU(),
            nn.Linear(hidden_dim, num_tokens * token_dim),
            nn.GELU(),
        )
        self.proj = nn.Linear(token_dim, width)
        # Not persistent: derived from the config, so checkpoints hold only trained tensors.
        self.pos_embedding = nn.Buffer(sincos_2d(*token_grid, width), persistent=False)

    def forward(self, tactile: torch.Tensor) -> torch.Tensor:
        flat = rearrange(tactile, "b h w -> b (h w)")  # (B, 120)
        tokens = rearrange(self.mlp(flat), "b (n d) -> b n d", n=self.num_tokens)  # (B, 36, d)
        return self.proj(tokens) + self.pos_embedding.to(tokens.dtype)  # (B, 36, D)


class ContactDetector(nn.Module):
    """The contact rule as a module of the model.

    forward: (B, 15, 8) raw map -> (contact (B,) bool, activity (B,) float32), where activity
    is the number of taxels above the rule's threshold.
    """

    def __init__(self, rule: ContactRule) -> None:
        super().__init__()
        self.rule = rule

    def forward(self, tactile_raw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        activity = self.rule.activity(tactile_raw).float()  # (B,)
        return activity > self.rule.min_count, activity


class ContactDebouncer:
    """Per-episode hysteresis on the contact flag: the flag turns on after `on_frames`
    consecutive contact frames and off after `off_frames` consecutive free frames.
    With the defaults (1, 1) it passes the detector's flag through unchanged."""

    def __init__(self, on_frames: int = 1, off_frames: int = 1) -> None:
        if on_frames < 1 or off_frames < 1:
            raise ValueError(f"debounce frames must be >= 1, got on={on_frames} off={off_frames}")
        self.on_frames, self.off_frames = on_frames, off_frames
        self.reset()

    def reset(self) -> None:
        self.state, self._run = False, 0

    def update(self, contact: bool) -> bool:
        """Feed one frame's detector output; returns the debounced flag."""
        self._run = 0 if contact == self.state else self._run + 1
        needed = self.off_frames if self.state else self.on_frames
        if self._run >= needed:
            self.state, self._run = contact, 0
        return self.state
