"""Small per-modality encoders shared by the diffusion baselines: the tactile map (both
baselines, so the comparison conditions on tactile the same way), the point cloud and the
proprioceptive state (DP3)."""

from __future__ import annotations

from einops import rearrange
from torch import Tensor, nn

from tacvla import keys


class TactileEncoder(nn.Module):
    """Normalized tactile maps (N, 15, 8) -> (N, feature_dim).

    Two 3x3 convolutions (the second with stride 2) keep the pad's spatial layout, which a
    flat MLP would have to learn; a linear layer then mixes the whole pad. The paper only
    says each modality is "encoded and concatenated as the condition"; this is our choice.
    """

    def __init__(self, channels: int = 16, feature_dim: int = 64) -> None:
        super().__init__()
        rows, cols = keys.TACTILE_SHAPE
        self.convs = nn.Sequential(
            nn.Conv2d(1, channels, 3, padding=1),
            nn.GroupNorm(max(1, channels // 8), channels),
            nn.Mish(),
            nn.Conv2d(channels, 2 * channels, 3, stride=2, padding=1),
            nn.GroupNorm(max(1, channels // 4), 2 * channels),
            nn.Mish(),
        )
        downsampled = ((rows + 1) // 2) * ((cols + 1) // 2)
        self.project = nn.Linear(2 * channels * downsampled, feature_dim)

    def forward(self, tactile: Tensor) -> Tensor:
        h = self.convs(rearrange(tactile, "n r c -> n 1 r c"))  # (N, 2C, 8, 4)
        return self.project(rearrange(h, "n c r w -> n (c r w)"))


class PointCloudEncoder(nn.Module):
    """DP3's point encoder: points (N, P, 3) -> (N, feature_dim).

    A per-point MLP 3-64-128-256 with LayerNorm and ReLU, max-pooled over points (order
    invariant), then a linear projection with LayerNorm (DP3's `PointNetEncoderXYZ`).
    """

    def __init__(self, hidden: tuple[int, ...] = (64, 128, 256), feature_dim: int = 64) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = 3
        for out in hidden:
            layers += [nn.Linear(width, out), nn.LayerNorm(out), nn.ReLU()]
            width = out
        self.point_mlp = nn.Sequential(*layers)
        self.project = nn.Sequential(nn.Linear(width, feature_dim), nn.LayerNorm(feature_dim))

    def forward(self, points: Tensor) -> Tensor:
        per_point = self.point_mlp(points)  # (N, P, 256)
        return self.project(per_point.amax(dim=1))


def mlp(in_dim: int, hidden: tuple[int, ...]) -> nn.Sequential:
    """Linear layers with ReLU between them (none after the last), e.g. DP3's state MLP
    `hidden` = (64, 64): in -> 64 -> ReLU -> 64."""
    layers: list[nn.Module] = []
    width = in_dim
    for index, out in enumerate(hidden):
        layers.append(nn.Linear(width, out))
        if index < len(hidden) - 1:
            layers.append(nn.ReLU())
        width = out
    return nn.Sequential(*layers)
