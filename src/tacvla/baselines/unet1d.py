"""The 1D temporal U-Net that denoises action chunks, conditioned through FiLM.

The architecture of Diffusion Policy's `ConditionalUnet1D` (Chi et al., 2023), which DP3
reuses: residual blocks of Conv1d + GroupNorm + Mish; every block receives a per-channel
scale and bias (FiLM) computed from [diffusion-step embedding, global condition]. The
action chunk's time axis is the 1D "image": two stride-2 downsamplings take H = 16 to 4.
"""

from __future__ import annotations

import itertools
import math

import torch
from einops import rearrange
from torch import Tensor, nn


class SinusoidalEmbedding(nn.Module):
    """(B,) diffusion steps -> (B, dim) sine-cosine features."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim % 2:
            raise ValueError(f"sinusoidal embedding dim must be even, got {dim}")
        self.dim = dim

    def forward(self, steps: Tensor) -> Tensor:
        half = self.dim // 2
        frequencies = torch.exp(
            -math.log(10_000) * torch.arange(half, device=steps.device) / (half - 1)
        )
        angles = steps.float()[:, None] * frequencies[None, :]  # (B, dim/2)
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class ConvBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish, length preserving."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, groups: int):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(groups, out_channels),
            nn.Mish(),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.block(x)


class FiLMResidualBlock(nn.Module):
    """Two conv blocks; the condition scales and shifts every channel after the first."""

    def __init__(
        self, in_channels: int, out_channels: int, cond_dim: int, kernel_size: int, groups: int
    ) -> None:
        super().__init__()
        self.first = ConvBlock(in_channels, out_channels, kernel_size, groups)
        self.second = ConvBlock(out_channels, out_channels, kernel_size, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_channels))
        self.skip = (
            nn.Conv1d(in_channels, out_channels, 1)
            if in_channels != out_channels
            else nn.Identity()
        )

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        """x (B, C_in, L), cond (B, cond_dim) -> (B, C_out, L)."""
        scale, bias = rearrange(self.film(cond), "b (two c) -> two b c 1", two=2)
        h = self.first(x) * scale + bias  # (B, C_out, L)
        return self.second(h) + self.skip(x)


class UnetLevel(nn.Module):
    """Two FiLM residual blocks, then a resampling (stride-2 conv, transposed conv or none).

    forward(x (B, C_in, L), cond) -> (features (B, C_out, L), resampled features)."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        cond_dim: int,
        kernel_size: int,
        groups: int,
        resample: nn.Module,
    ) -> None:
        super().__init__()
        self.first = FiLMResidualBlock(in_channels, out_channels, cond_dim, kernel_size, groups)
        self.second = FiLMResidualBlock(out_channels, out_channels, cond_dim, kernel_size, groups)
        self.resample = resample

    def forward(self, x: Tensor, cond: Tensor) -> tuple[Tensor, Tensor]:
        h = self.second(self.first(x, cond), cond)
        return h, self.resample(h)


class ConditionalUnet1D(nn.Module):
    """Noise (or sample) prediction for an action chunk.

    forward(x (B, H, A), steps (B,), global_cond (B, G)) -> (B, H, A). H must be divisible
    by 2 ** (len(down_dims) - 1).
    """

    def __init__(
        self,
        action_dim: int,
        global_cond_dim: int,
        down_dims: tuple[int, ...] = (512, 1024, 2048),
        step_embed_dim: int = 128,
        kernel_size: int = 5,
        groups: int = 8,
    ) -> None:
        super().__init__()
        self.step_encoder = nn.Sequential(
            SinusoidalEmbedding(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        cond_dim = step_embed_dim + global_cond_dim
        self.downsamplings = len(down_dims) - 1

        def level(c_in: int, c_out: int, resample: nn.Module) -> UnetLevel:
            return UnetLevel(c_in, c_out, cond_dim, kernel_size, groups, resample)

        self.down = nn.ModuleList()
        for index, (c_in, c_out) in enumerate(itertools.pairwise((action_dim, *down_dims))):
            deepest = index == len(down_dims) - 1
            downsample = nn.Identity() if deepest else nn.Conv1d(c_out, c_out, 3, 2, 1)
            self.down.append(level(c_in, c_out, downsample))
        deepest_dim = down_dims[-1]
        self.mid = level(deepest_dim, deepest_dim, nn.Identity())
        self.up = nn.ModuleList()
        for c_out, c_in in reversed(list(itertools.pairwise(down_dims))):
            # input = this level's features concatenated with the matching skip connection
            upsample = nn.ConvTranspose1d(c_out, c_out, 4, stride=2, padding=1)
            self.up.append(level(2 * c_in, c_out, upsample))
        self.head = nn.Sequential(
            ConvBlock(down_dims[0], down_dims[0], kernel_size, groups),
            nn.Conv1d(down_dims[0], action_dim, 1),
        )

    def forward(self, x: Tensor, steps: Tensor, global_cond: Tensor) -> Tensor:
        horizon = x.shape[1]
        if horizon % (2**self.downsamplings):
            raise ValueError(
                f"action horizon {horizon} must be divisible by {2**self.downsamplings} "
                f"for a U-Net with {self.downsamplings + 1} levels"
            )
        cond = torch.cat([self.step_encoder(steps), global_cond], dim=-1)  # (B, cond_dim)
        h = rearrange(x, "b h a -> b a h")
        skips = []
        for down in self.down:
            skip, h = down(h, cond)
            skips.append(skip)
        _, h = self.mid(h, cond)
        # The deepest skip pairs with the mid output. The shallowest skip stays unused, as in
        # the public ConditionalUnet1D (kept so parameter counts and behaviour match).
        for up in self.up:
            _, h = up(torch.cat([h, skips.pop()], dim=1), cond)
        return rearrange(self.head(h), "b a h -> b h a")
