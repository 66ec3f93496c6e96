"""Image resizing as pi05_base saw its images (openpi's resize_with_pad, antialiased)."""

from __future__ import annotations

import pytest
import torch

from tacvla.model.preprocess import resize_with_pad


@pytest.mark.parametrize(
    ("height", "width", "content"),
    # openpi: ratio = max(W / R, H / R), sizes int(H / ratio) x int(W / ratio), padding split
    # with the odd pixel after; 101 x 150 -> 150 x 224 (rounding would give 151).
    [(101, 150, (37, 187, 0, 224)), (480, 640, (28, 196, 0, 224)), (150, 101, (0, 224, 37, 187))],
)
def test_sizes_and_padding_follow_openpi(height, width, content):
    white = torch.full((1, height, width, 3), 255, dtype=torch.uint8)
    out = resize_with_pad(white, 224)
    assert out.shape == (1, 3, 224, 224)
    top, bottom, left, right = content
    inside = torch.zeros(224, 224, dtype=torch.bool)
    inside[top:bottom, left:right] = True
    assert (out[0, :, inside] > 1.0 - 1e-5).all() and (out[0, :, ~inside] == -1.0).all()


def test_downsampling_is_antialiased():
    # A one-pixel checkerboard shrunk 3x: antialiasing averages it to mid grey; plain
    # bilinear (LeRobot's F.interpolate) samples pixel centres and keeps black and white.
    rows, cols = torch.meshgrid(torch.arange(192), torch.arange(192), indexing="ij")
    board = (((rows + cols) % 2) * 255).to(torch.uint8)
    images = board[None, :, :, None].expand(1, 192, 192, 3).contiguous()
    out = resize_with_pad(images, 64)
    assert out.abs().max() < 0.05
