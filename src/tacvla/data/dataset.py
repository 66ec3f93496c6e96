"""Training samples: observation (or a short history) at frame t plus the action chunk
a_{t:t+H}, drawn from one or more LeRobot v3 datasets (one per task for multi-task training).

Samples are raw (uint8 images, un-normalized state / tactile / actions): every model
normalizes inside, from `ChunkDataset.stats`. Each item:

    observation.images.<cam>  uint8   (H, W, 3)      or (T, H, W, 3) when n_obs_steps = T > 1
    observation.state         float32 (S,)           or (T, S)
    observation.tactile       float32 (15, 8)        or (T, 15, 8)
    observation.point_cloud   float32 (N, 3)         or (T, N, 3)   (include_point_cloud only)
    observation.environment_state  float32 (E,)      or (T, E)  (include_environment_state
                                                      only: privileged, for diagnosis)
    observation.image_features.<cam>  float16 (h, w, C)  in place of the camera's image
                                                      with a `frame_encoder` (frozen tower)
    action                    float32 (H, A)         frames t .. t+H-1
    action_is_pad             bool    (H,)           True past the episode's last frame
    prompt                    str
    episode_index, frame_index, dataset_index   int

The history repeats the first frame before an episode starts; the chunk repeats the last
action past its end (and flags it), as LeRobot's delta-timestamp padding does.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tacvla import keys
from tacvla.data.features import FrameEncoder, cached_features
from tacvla.data.lerobot_v3 import LeRobotV3Dataset
from tacvla.data.stats import Stats, aggregate_stats, compute_stats


@dataclass
class _Source:
    """One dataset's arrays (rows = frames, episode after episode) and its sample rows."""

    arrays: dict[str, np.ndarray]  # key -> (N, ...), possibly memory-mapped
    episode_start: np.ndarray  # (N,) first row of each row's episode
    episode_stop: np.ndarray  # (N,) one past the last row of each row's episode
    episode_index: np.ndarray  # (N,)
    frame_index: np.ndarray  # (N,)
    prompts: list[str]  # per row, shared strings
    sample_rows: np.ndarray  # (M,) rows that are samples (the selected episodes)


class ChunkDataset(torch.utils.data.Dataset):
    """Chunked samples over the LeRobot v3 datasets at `roots` (see the module docstring).

    `episodes` selects episode indices, applied to every root (e.g. a train / validation
    split); None takes all. Everything is held in memory as numpy (videos memory-mapped from
    their decode cache), so drawing a sample is a few array lookups.
    """

    def __init__(
        self,
        roots: str | Path | Sequence[str | Path],
        action_horizon: int,
        n_obs_steps: int = 1,
        cameras: Sequence[str] = keys.CAMERAS,
        include_point_cloud: bool = False,
        episodes: Sequence[int] | None = None,
        include_environment_state: bool = False,
        frame_encoder: FrameEncoder | None = None,
    ):
        if action_horizon < 1 or n_obs_steps < 1:
            raise ValueError(
                f"action_horizon and n_obs_steps must be >= 1, got {action_horizon}, {n_obs_steps}"
            )
        roots = [roots] if isinstance(roots, str | Path) else list(roots)
        if not roots:
            raise ValueError("ChunkDataset needs at least one dataset root")
        self.action_horizon, self.n_obs_steps = action_horizon, n_obs_steps
        self.image_keys = [keys.image_key(camera) for camera in cameras]
        # The recorded features a sample is made of (each must be in every dataset)...
        self.recorded_keys = [*self.image_keys, keys.STATE, keys.TACTILE]
        if include_point_cloud:
            self.recorded_keys.append(keys.POINT_CLOUD)
        if include_environment_state:
            self.recorded_keys.append(keys.ENVIRONMENT_STATE)
        # ...and the keys it yields: with a frozen tower, each camera's cached cells.
        self.frame_encoder = frame_encoder
        self._camera_keys = {
            image: keys.image_feature_key(camera) if frame_encoder else image
            for camera, image in zip(cameras, self.image_keys, strict=True)
        }
        self.observation_keys = [self._camera_keys.get(k, k) for k in self.recorded_keys]
        self.datasets = [LeRobotV3Dataset(root) for root in roots]
        self.shapes = self._check_shapes()
        self._sources = [self._load(dataset, episodes) for dataset in self.datasets]
        sizes = [len(source.sample_rows) for source in self._sources]
        self._offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self._obs_steps = np.arange(-(n_obs_steps - 1), 1)  # (T,) e.g. [-1, 0]
        self._action_steps = np.arange(action_horizon)  # (H,)

    def _check_shapes(self) -> dict[str, tuple[int, ...]]:
        shapes: dict[str, tuple[int, ...]] = {}
        for dataset in self.datasets:
            for key in [*self.recorded_keys, keys.ACTION]:
                if key not in dataset.features:
                    raise KeyError(
                        f"{dataset.root} has no feature {key!r}; it has {sorted(dataset.features)}"
                    )
                shape = tuple(dataset.features[key]["shape"])
                if shapes.setdefault(key, shape) != shape:
                    raise ValueError(
                        f"{key}: shape {shape} in {dataset.root}, {shapes[key]} in "
                        f"{self.datasets[0].root}; datasets trained together must agree"
                    )
        return shapes

    def _load(self, dataset: LeRobotV3Dataset, episodes: Sequence[int] | None) -> _Source:
        frames = dataset.frames()
        cameras = set(self._camera_keys.values())
        arrays = {
            key: frames[key] for key in [*self.observation_keys, keys.ACTION]
            if key not in cameras
        }  # fmt: skip
        for image, key in self._camera_keys.items():
            if self.frame_encoder is None:
                arrays[key] = dataset.video(image, cache=True)  # memory-mapped: lookups
            else:
                arrays[key] = cached_features(dataset, image, self.frame_encoder)
        num_frames = dataset.num_frames
        episode_start = np.empty(num_frames, np.int64)
        episode_stop = np.empty(num_frames, np.int64)
        for i in range(dataset.num_episodes):
            start, stop = dataset.episode_range(i)
            episode_start[start:stop], episode_stop[start:stop] = start, stop
        selected = range(dataset.num_episodes) if episodes is None else episodes
        unknown = [i for i in selected if not 0 <= i < dataset.num_episodes]
        if unknown:
            raise IndexError(
                f"episodes {unknown} not in {dataset.root} ({dataset.num_episodes} episodes)"
            )
        ranges = [dataset.episode_range(i) for i in selected]
        sample_rows = np.concatenate([np.arange(a, b) for a, b in ranges] or [np.zeros(0, int)])
        return _Source(
            arrays=arrays,
            episode_start=episode_start,
            episode_stop=episode_stop,
            episode_index=frames["episode_index"],
            frame_index=frames["frame_index"],
            prompts=[dataset.tasks[t] for t in frames["task_index"]],
            sample_rows=sample_rows.astype(np.int64),
        )

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"sample {index} out of range for {len(self)} samples")
        index %= len(self)
        source_index = int(np.searchsorted(self._offsets, index, side="right") - 1)
        source = self._sources[source_index]
        row = int(source.sample_rows[index - self._offsets[source_index]])
        start, stop = source.episode_start[row], source.episode_stop[row]

        if self.n_obs_steps == 1:
            obs_rows: int | np.ndarray = row
        else:
            obs_rows = np.maximum(row + self._obs_steps, start)  # (T,) repeat the first frame
        action_rows = row + self._action_steps  # (H,)
        is_pad = action_rows >= stop
        action_rows = np.minimum(action_rows, stop - 1)  # repeat the last action

        item: dict[str, Any] = {
            key: torch.from_numpy(np.array(source.arrays[key][obs_rows]))
            for key in self.observation_keys
        }
        item[keys.ACTION] = torch.from_numpy(source.arrays[keys.ACTION][action_rows])
        item[keys.ACTION_IS_PAD] = torch.from_numpy(is_pad)
        item[keys.PROMPT] = source.prompts[row]
        item["episode_index"] = int(source.episode_index[row])
        item["frame_index"] = int(source.frame_index[row])
        item["dataset_index"] = source_index
        return item

    @property
    def tasks(self) -> list[str]:
        """Every prompt across the datasets, in order of first appearance."""
        return list(dict.fromkeys(task for dataset in self.datasets for task in dataset.tasks))

    @property
    def stats(self) -> Stats:
        """Normalization stats over all datasets (each root's `meta/stats.json`, computed if
        missing; combined with `aggregate_stats` when there are several)."""
        per_dataset = [dataset.stats or compute_stats(dataset) for dataset in self.datasets]
        return per_dataset[0] if len(per_dataset) == 1 else aggregate_stats(per_dataset)


def collate(samples: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Batch samples: tensors stacked on a new first axis, ints as an int64 tensor, strings
    (the prompts) kept as list[str]."""
    if not samples:
        raise ValueError("collate got an empty batch")
    batch: dict[str, Any] = {}
    for key, first in samples[0].items():
        values = [sample[key] for sample in samples]
        if isinstance(first, torch.Tensor):
            # Stacked by numpy: torch.stack spreads large uint8 copies over its intra-op
            # threads, which on a loaded CPU made batching ~10x slower than the copy itself.
            batch[key] = torch.from_numpy(np.stack([value.numpy() for value in values]))
        elif isinstance(first, str):
            batch[key] = values
        else:
            batch[key] = torch.as_tensor(values)
    return batch
