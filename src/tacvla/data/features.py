"""Frozen vision features, computed once per recorded frame and memory-mapped afterwards.

A model whose vision tower is frozen (`VisionConfig.encoder="efficientnet_lite0"`) sees the
same features for a frame at every epoch, so training reads them from a cache instead of
running the tower on every sample: `ChunkDataset(..., frame_encoder=...)` then yields
`keys.image_feature_key(cam)` (h, w, C) float16 cells in place of each camera's image. At
inference the model encodes raw images itself, with the same preprocessing (a test pins the
two to each other).

The cache lives beside the decoded-video cache, `<root>/.tacvla_cache/`, named after the
encoder, the camera and the number of frames, and is written atomically.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from tacvla.atomic_files import write_atomic
from tacvla.data.lerobot_v3 import DECODE_CACHE_DIR, LeRobotV3Dataset, _save_npy

BATCH_FRAMES = 64


@dataclass(frozen=True)
class FrameEncoder:
    """`encode`: uint8 (n, H, W, 3) frames -> (n, h, w, C) float features. `name` identifies
    the encoder and its preprocessing in the cache's file names (change it when either
    changes)."""

    name: str
    encode: Callable[[np.ndarray], np.ndarray]


def cached_features(dataset: LeRobotV3Dataset, key: str, encoder: FrameEncoder) -> np.ndarray:
    """(N, h, w, C) float16 features of every frame of video `key`, memory-mapped."""
    camera = key.rsplit(".", 1)[-1]
    name = f"features-{encoder.name}-{camera}-{dataset.num_frames}frames.npy"
    path = dataset.root / DECODE_CACHE_DIR / name
    if not path.exists():
        frames = dataset.video(key, cache=True)  # (N, H, W, 3) uint8, memory-mapped
        parts = [
            np.asarray(encoder.encode(frames[start : start + BATCH_FRAMES]), dtype=np.float16)
            for start in tqdm(
                range(0, len(frames), BATCH_FRAMES),
                desc=f"{encoder.name} features of {camera}",
                leave=False,
            )
        ]
        features = np.concatenate(parts)
        write_atomic(path, lambda tmp: _save_npy(tmp, features))
    return np.load(path, mmap_mode="r")
