"""The object's pose read linearly off the frozen tower's cells: a diagnostic input.

`results/diagnosis/` finds the pixel policies reading the object off the arm: a readout of
the object-minus-gripper offset, even a linear one from the frozen EfficientNet-Lite0 cells
alone, is precise on demonstration frames and follows the arm on the frames a policy's own
rollouts reach, while a readout of the object's *position* from the same cells holds up
far better there (`diagnosis_probes.py --probes localization_rollout`). This module asks
whether a policy given that position succeeds:

- `PoseReadout` is a ridge regression from both cameras' cells to `keys.ENVIRONMENT_STATE`
  (the object's position and rotation), its penalty chosen on held-back episodes;
- `write_estimated_pose_dataset` copies a dataset with its recorded environment state
  replaced by the readout's out-of-fold estimate (each episode's frames read by a readout
  fitted without that episode, so the policy trains on estimates as noisy as it will
  meet), and saves the readout fitted on every episode beside it;
- `estimated_pose_envs` is an `EvalPlan.env_factory` whose environments report that
  readout's estimate, from the frames they render, in place of the true pose.

With both, `tacvla_privileged` reads the pose from pixels alone, through a structure
(position from the images, the gripper from its state) that the probes found far less
prone to the shortcut than an offset read end to end.
Training reads the recorded pose as the readout's target only; nothing here is a method
of the benchmark.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tacvla import keys
from tacvla.data.features import FrameEncoder, cached_features
from tacvla.data.lerobot_v3 import DECODE_CACHE_DIR, STATS_PATH, LeRobotV3Dataset
from tacvla.evaluate.runner import EnvFactory, EnvNeeds, TransformedObservations, sim_env

READOUT_FILE = "pose_readout.npz"
PENALTIES = (1e-4, 1e-3, 1e-2, 0.1, 1.0, 10.0)  # per standardized input feature
CAMERAS = (keys.FRONT_IMAGE, keys.WRIST_IMAGE)


def ridge(x: np.ndarray, y: np.ndarray, penalty: float) -> tuple[np.ndarray, np.ndarray]:
    """(weights, bias) of ridge regression, solved in its dual form (frames << features)."""
    mean_x, mean_y = x.mean(0), y.mean(0)
    xc = x - mean_x
    alpha = np.linalg.solve(xc @ xc.T + penalty * np.eye(len(x)), y - mean_y)
    weights = xc.T @ alpha
    return weights, mean_y - mean_x @ weights


@dataclass(frozen=True)
class PoseReadout:
    """Standardize the inputs, then a linear map: (n, F) features -> (n, T) targets."""

    scale: np.ndarray  # (F,)
    weights: np.ndarray  # (F, T)
    bias: np.ndarray  # (T,)
    penalty: float

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, np.float64) / self.scale) @ self.weights + self.bias

    @classmethod
    def fit(cls, x: np.ndarray, y: np.ndarray, episode: np.ndarray) -> PoseReadout:
        """Ridge of `y` on `x`, its penalty the one with the lowest median error on the last
        fifth of the episodes when fitted on the rest, then refitted on every frame."""
        x = np.asarray(x, np.float64)
        scale = x.std(0) + 1e-6
        x = x / scale
        fit_rows = episode < np.percentile(episode, 80)

        def held_back_error(penalty: float) -> float:
            weights, bias = ridge(x[fit_rows], y[fit_rows], penalty * x.shape[1])
            error = x[~fit_rows] @ weights + bias - y[~fit_rows]
            return float(np.median(np.linalg.norm(error, axis=1)))

        penalty = min(PENALTIES, key=held_back_error)
        weights, bias = ridge(x, y, penalty * x.shape[1])
        return cls(scale, weights, bias, penalty)

    def save(self, path: Path) -> None:
        np.savez(path, scale=self.scale, weights=self.weights, bias=self.bias,
                 penalty=self.penalty)  # fmt: skip

    @classmethod
    def load(cls, path: Path) -> PoseReadout:
        with np.load(path) as saved:
            return cls(saved["scale"], saved["weights"], saved["bias"], float(saved["penalty"]))


def out_of_fold(x: np.ndarray, y: np.ndarray, episode: np.ndarray, folds: int) -> np.ndarray:
    """Each frame's estimate from a readout fitted on the other folds' episodes (folds are
    contiguous runs of episodes)."""
    fold = np.searchsorted(np.quantile(np.unique(episode), np.linspace(0, 1, folds + 1)[1:-1]),
                           episode, side="right")  # fmt: skip
    estimate = np.empty_like(y, dtype=np.float64)
    for k in range(folds):
        held = fold == k
        estimate[held] = PoseReadout.fit(x[~held], y[~held], episode[~held])(x[held])
    return estimate


def cell_features(cells: list[np.ndarray]) -> np.ndarray:
    """Per-camera (n, h, w, C) cells -> (n, cameras * h * w * C), cameras side by side."""
    return np.concatenate([np.asarray(c, np.float32).reshape(len(c), -1) for c in cells], 1)


def write_estimated_pose_dataset(
    source: Path, out: Path, encoder: FrameEncoder, folds: int = 5
) -> dict[str, Any]:
    """Copy `source` to `out` with `keys.ENVIRONMENT_STATE` replaced by the readout's
    out-of-fold estimate (videos and decoded caches linked, statistics recomputed on
    first use), and save the readout fitted on every episode as `out/READOUT_FILE`.
    Returns how far the estimated positions are from the recorded ones (cm)."""
    dataset = LeRobotV3Dataset(source)
    x = cell_features([cached_features(dataset, key, encoder) for key in CAMERAS])
    pose = np.asarray(dataset.frames()[keys.ENVIRONMENT_STATE], np.float64)
    episode = np.repeat(np.arange(dataset.num_episodes),
                        [e["length"] for e in dataset.episodes])  # fmt: skip
    estimate = out_of_fold(x, pose, episode, folds)
    readout = PoseReadout.fit(x, pose, episode)

    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(source / "meta", out / "meta")
    (out / STATS_PATH).unlink(missing_ok=True)  # the environment state's statistics change
    for linked in ("videos", DECODE_CACHE_DIR):
        (out / linked).symlink_to((source / linked).resolve(), target_is_directory=True)
    written = 0
    for path in (source / "data").rglob("*.parquet"):
        table = pq.read_table(path)
        rows = estimate[table.column("index").to_numpy()].astype(np.float32)  # global frames
        written += table.num_rows
        column = table.schema.get_field_index(keys.ENVIRONMENT_STATE)
        kind = table.schema.field(column).type
        table = table.set_column(column, keys.ENVIRONMENT_STATE, pa.array(list(rows), kind))
        target = out / path.relative_to(source)
        target.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, target)
    if written != len(estimate):
        raise ValueError(f"{source}: parquet rows {written} != frames {len(estimate)}")
    readout.save(out / READOUT_FILE)
    error_cm = np.linalg.norm(estimate[:, :3] - pose[:, :3], axis=1) * 100
    summary = {
        "frames": len(pose),
        "penalty": readout.penalty,
        "out_of_fold_position_error_cm": {
            "median": round(float(np.median(error_cm)), 2),
            "within_1cm": round(float((error_cm < 1).mean()), 3),
        },
    }
    (out / "pose_readout.json").write_text(json.dumps(summary, indent=2))
    return summary


class EstimatedPoseEnv(TransformedObservations):
    """`env` reporting, as `keys.ENVIRONMENT_STATE`, `readout`'s estimate from the frames it
    renders instead of the simulator's true pose."""

    def __init__(self, env: Any, readout: PoseReadout, encoder: FrameEncoder) -> None:
        super().__init__(env)
        self.readout, self.encoder = readout, encoder

    def transform(self, obs: dict[str, Any]) -> dict[str, Any]:
        cells = [self.encoder.encode(np.asarray(obs[key])[None]) for key in CAMERAS]
        estimate = self.readout(cell_features(cells))[0].astype(np.float32)
        return {**obs, keys.ENVIRONMENT_STATE: estimate}


def estimated_pose_envs(data_dir: Path, encoder: FrameEncoder) -> EnvFactory:
    """An `EvalPlan.env_factory`: the simulated task, its pose estimated by the readout that
    `write_estimated_pose_dataset` saved in `data_dir/<task>/`."""

    def factory(task: str, condition: str, image_size: int, needs: EnvNeeds):
        env, prompt = sim_env(task, condition, image_size, needs)
        readout = PoseReadout.load(data_dir / task / READOUT_FILE)
        return EstimatedPoseEnv(env, readout, encoder), prompt

    return factory
