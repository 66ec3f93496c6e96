"""Diffusion Policy's image encoders: a ResNet18 with GroupNorm and spatial-softmax keypoints,
or (`dp_effnet`) spatial-softmax keypoints over the cells of a frozen, ImageNet-pretrained
EfficientNet-Lite0.

Written here (torchvision cannot be installed beside this torch). As in the public
robomimic-based encoder, BatchNorm is replaced by GroupNorm (channels // 16 groups), because
BatchNorm statistics interact badly with EMA weights and small batches, and global average
pooling is replaced by spatial softmax, which keeps *where* features fire.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn


def _group_norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(max(1, channels // 16), channels)


class BasicBlock(nn.Module):
    """ResNet basic block (two 3x3 convs) with GroupNorm."""

    def __init__(self, in_channels: int, out_channels: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride, 1, bias=False)
        self.norm1 = _group_norm(out_channels)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False)
        self.norm2 = _group_norm(out_channels)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_channels != out_channels:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride, bias=False),
                _group_norm(out_channels),
            )

    def forward(self, x: Tensor) -> Tensor:
        h = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(h)) + self.shortcut(x))


class ResNet18(nn.Module):
    """ResNet18 trunk without pooling or classifier: (N, 3, H, W) -> (N, 8 * width, H/32, W/32).

    `width` = 64 is the standard network; smaller widths make a CPU-sized variant.
    """

    def __init__(self, width: int = 64) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, width, 7, 2, 3, bias=False),
            _group_norm(width),
            nn.ReLU(),
            nn.MaxPool2d(3, 2, 1),
        )
        stages = []
        in_channels = width
        for stage, out_channels in enumerate((width, 2 * width, 4 * width, 8 * width)):
            stride = 1 if stage == 0 else 2
            stages += [BasicBlock(in_channels, out_channels, stride)]
            stages += [BasicBlock(out_channels, out_channels, 1)]
            in_channels = out_channels
        self.stages = nn.Sequential(*stages)
        self.out_channels = in_channels

    def forward(self, x: Tensor) -> Tensor:
        return self.stages(self.stem(x))


class SpatialSoftmax(nn.Module):
    """(N, C, h, w) feature maps -> (N, 2K): the expected (x, y) in [-1, 1] of K keypoints,
    each a softmax over the positions of one learned 1x1-conv channel."""

    def __init__(self, in_channels: int, num_keypoints: int) -> None:
        super().__init__()
        self.keypoints = nn.Conv2d(in_channels, num_keypoints, 1)

    def forward(self, features: Tensor) -> Tensor:
        _, _, height, width = features.shape
        logits = rearrange(self.keypoints(features), "n k h w -> n k (h w)")
        attention = logits.softmax(dim=-1)  # (N, K, h*w)
        ys, xs = torch.meshgrid(
            torch.linspace(-1.0, 1.0, height, device=features.device),
            torch.linspace(-1.0, 1.0, width, device=features.device),
            indexing="ij",
        )
        grid = torch.stack([xs.flatten(), ys.flatten()], dim=-1)  # (h*w, 2)
        return rearrange(attention @ grid, "n k xy -> n (k xy)")


class ImageEncoder(nn.Module):
    """One camera: uint8-derived images in [-1, 1] (N, 3, H, W) -> (N, feature_dim).

    Resizes to `image_size` (a no-op when it matches), crops `crop_size` (random per image in
    training, centred in eval, as Diffusion Policy's CropRandomizer), then ResNet18 ->
    spatial softmax -> linear, as robomimic's VisualCore.
    """

    def __init__(
        self,
        image_size: int,
        crop_size: int,
        width: int = 64,
        num_keypoints: int = 32,
        feature_dim: int = 64,
    ) -> None:
        super().__init__()
        if crop_size > image_size:
            raise ValueError(f"crop_size {crop_size} is larger than image_size {image_size}")
        self.image_size, self.crop_size = image_size, crop_size
        self.backbone = ResNet18(width)
        self.pool = SpatialSoftmax(self.backbone.out_channels, num_keypoints)
        self.project = nn.Linear(2 * num_keypoints, feature_dim)

    def forward(self, images: Tensor) -> Tensor:
        if images.shape[-2:] != (self.image_size, self.image_size):
            images = F.interpolate(
                images, size=(self.image_size, self.image_size), mode="bilinear", antialias=True
            )
        images = self._crop(images)
        return self.project(self.pool(self.backbone(images)))

    def _crop(self, images: Tensor) -> Tensor:
        n = images.shape[0]
        size, margin = self.crop_size, self.image_size - self.crop_size
        if not self.training or margin == 0:
            start = margin // 2
            return images[..., start : start + size, start : start + size]
        top = torch.randint(0, margin + 1, (n,), device=images.device)
        left = torch.randint(0, margin + 1, (n,), device=images.device)
        offsets = torch.arange(size, device=images.device)
        rows = (top[:, None] + offsets)[:, :, None]  # (N, size, 1)
        cols = (left[:, None] + offsets)[:, None, :]  # (N, 1, size)
        batch = torch.arange(n, device=images.device)[:, None, None]
        # advanced indexing around the channel slice puts the indexed axes first
        return rearrange(images[batch, :, rows, cols], "n h w c -> n c h w")


class PretrainedCellsEncoder(nn.Module):
    """One camera's (N, C, h, w) cells of a frozen pretrained CNN -> (N, feature_dim): spatial
    softmax keypoints, then linear, as `ImageEncoder` reads its ResNet's map (robomimic's
    VisualCore on a pretrained trunk). The trunk itself is shared and frozen
    (`ImageTactileEncoder`), so its cells can be cached once per recorded frame."""

    def __init__(self, channels: int, num_keypoints: int, feature_dim: int) -> None:
        super().__init__()
        self.pool = SpatialSoftmax(channels, num_keypoints)
        self.project = nn.Linear(2 * num_keypoints, feature_dim)

    def forward(self, cells: Tensor) -> Tensor:
        return self.project(self.pool(cells))
