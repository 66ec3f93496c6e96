"""Normalization statistics in LeRobot's `meta/stats.json` layout.

Per feature: `min`, `max`, `mean`, `std`, `q01`, `q10`, `q50`, `q90`, `q99` (each with the
feature's own shape, so per dimension; images per channel as (3, 1, 1) on a [0, 1] scale,
as LeRobot stores them) and `count` (1,) = the number of frames. Models normalize from them
(quantile for pi0.5, z-score for the others); a constant dimension has q01 == q99 and
std == 0, and guarding that division is the normalizer's job.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from tacvla.data.lerobot_v3 import LeRobotV3Dataset

QUANTILES: dict[str, float] = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
MAX_IMAGE_FRAMES = 200  # frames per episode sampled for image stats (LeRobot samples too)

Stats = dict[str, dict[str, np.ndarray]]


def feature_stats(values: np.ndarray, feature: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Stats of one feature over frames. `values`: (T, *shape); (T,) for shape (1,);
    (T, H, W, 3) uint8 for images and videos (reduced per channel, scaled to [0, 1])."""
    num_frames = len(values)
    if num_frames == 0:
        raise ValueError("cannot compute stats of a feature with no frames")
    if feature["dtype"] in ("video", "image"):
        step = max(1, num_frames // MAX_IMAGE_FRAMES)
        pixels = values[::step].reshape(-1, values.shape[-1]).astype(np.float64) / 255.0
        stats = _stats_over_first_axis(pixels)
        stats = {name: value.reshape(-1, 1, 1) for name, value in stats.items()}  # (3, 1, 1)
    else:
        samples = np.asarray(values, dtype=np.float64).reshape(num_frames, *feature["shape"])
        stats = _stats_over_first_axis(samples)
    stats["count"] = np.array([num_frames])
    return stats


def _stats_over_first_axis(samples: np.ndarray) -> dict[str, np.ndarray]:
    quantiles = np.quantile(samples, list(QUANTILES.values()), axis=0)
    stats = {
        "min": samples.min(axis=0),
        "max": samples.max(axis=0),
        "mean": samples.mean(axis=0),
        "std": samples.std(axis=0),
    }
    stats.update(dict(zip(QUANTILES, quantiles, strict=True)))
    return stats


def aggregate_stats(stats_list: list[Stats]) -> Stats:
    """Combine per-episode stats as LeRobot does: exact min / max / mean / std (parallel
    variance), and quantiles as a conservative envelope (the min over episodes of the lower
    quantiles, the max of the upper ones), since exact quantiles cannot be recovered."""
    if not stats_list:
        raise ValueError("aggregate_stats needs at least one stats dict")
    combined: Stats = {}
    for key in {key for stats in stats_list for key in stats}:
        parts = [stats[key] for stats in stats_list if key in stats]
        counts = np.array([float(part["count"][0]) for part in parts])
        shape = (-1,) + (1,) * parts[0]["mean"].ndim
        weights = (counts / counts.sum()).reshape(shape)
        means = np.stack([part["mean"] for part in parts])
        mean = (weights * means).sum(axis=0)
        variances = np.stack([part["std"] ** 2 for part in parts]) + (means - mean) ** 2
        combined[key] = {
            "min": np.min([part["min"] for part in parts], axis=0),
            "max": np.max([part["max"] for part in parts], axis=0),
            "mean": mean,
            "std": np.sqrt((weights * variances).sum(axis=0)),
            "count": np.array([int(counts.sum())]),
        }
        for name, level in QUANTILES.items():
            reduce = np.min if level <= 0.5 else np.max
            combined[key][name] = reduce([part[name] for part in parts], axis=0)
    return combined


def compute_stats(dataset: LeRobotV3Dataset) -> Stats:
    """Exact stats of every feature over all frames of `dataset` (images: sampled frames of
    every episode). Returns {key: {"min", "max", "mean", "std", "q01", ..., "q99", "count"}}."""
    frames = dataset.frames()
    stats: Stats = {
        key: feature_stats(values, dataset.features[key]) for key, values in frames.items()
    }
    for key in dataset.video_keys:
        # One episode decoded at a time: memory stays bounded and no decode cache is written
        # into the dataset (a full disk must not fail the statistics step).
        sampled_parts = []
        for i in range(dataset.num_episodes):
            episode = dataset.episode_video(key, i)  # (T, H, W, 3)
            sampled_parts.append(episode[:: max(1, len(episode) // MAX_IMAGE_FRAMES)])
        sampled = np.concatenate(sampled_parts)
        stats[key] = feature_stats(sampled, dataset.features[key])
        stats[key]["count"] = np.array([dataset.num_frames])
    return stats


def stats_to_json(stats: Stats) -> dict[str, dict[str, list]]:
    return {
        key: {name: np.asarray(v).tolist() for name, v in ft.items()} for key, ft in stats.items()
    }


def stats_from_json(raw: Mapping[str, Mapping[str, Any]]) -> Stats:
    return {
        key: {name: np.atleast_1d(np.asarray(v)) for name, v in ft.items()}
        for key, ft in raw.items()
    }
