"""`tacvla.pose_readout`: a readout that sees the object recovers its pose and one that does
not cannot; the training copy carries estimates made without each frame's own episode; the
evaluation env reports the estimate from its frames, never the true pose."""

from __future__ import annotations

import numpy as np
import pytest

from tacvla import keys
from tacvla.data.features import FrameEncoder
from tacvla.data.lerobot_v3 import LeRobotV3Dataset, LeRobotV3Writer
from tacvla.data.video import LOSSLESS_VIDEO
from tacvla.pose_readout import (
    READOUT_FILE,
    EstimatedPoseEnv,
    PoseReadout,
    out_of_fold,
    write_estimated_pose_dataset,
)

SIZE = 8  # px


def _frame(pose: np.ndarray) -> np.ndarray:
    # An image whose first three pixels spell the pose (in [0, 1] per value): what a camera
    # shows of where the object is, with noise elsewhere.
    rng = np.random.default_rng(int(pose.sum() * 1e6) % 2**32)
    image = rng.integers(0, 256, (SIZE, SIZE, 3), np.uint8)
    image[0, :3, :] = np.clip(pose[:3, None] * 255, 0, 255).astype(np.uint8)
    return image


# The first three pixels as features (cells of 1 x 1 x 9): a linear readout recovers the pose.
ENCODER = FrameEncoder(
    "first-pixels", lambda frames: np.asarray(frames[:, :1, :3], np.float32).reshape(-1, 1, 1, 9)
)


def test_the_readout_reads_what_the_features_show_and_nothing_else():
    rng = np.random.default_rng(0)
    pose = rng.uniform(0, 1, (400, 3))
    episode = np.repeat(np.arange(40), 10)
    shows = np.concatenate([pose, rng.standard_normal((400, 20))], axis=1)
    readout = PoseReadout.fit(shows[:300], pose[:300], episode[:300])
    assert np.abs(readout(shows[300:]) - pose[300:]).max() < 0.01
    blind = PoseReadout.fit(shows[:300, 3:], pose[:300], episode[:300])
    assert np.abs(blind(shows[300:, 3:]) - pose[300:]).mean() > 0.1


def test_out_of_fold_estimates_never_saw_their_own_episode():
    # Features that identify each episode and nothing else: a readout that saw the episode
    # recalls its pose; one fitted without it cannot.
    rng = np.random.default_rng(1)
    episode = np.repeat(np.arange(20), 5)
    pose = np.repeat(rng.uniform(0, 1, (20, 2)), 5, axis=0)
    identity = np.eye(20)[episode] + 1e-3 * rng.standard_normal((100, 20))
    in_sample = PoseReadout.fit(identity, pose, episode)(identity)
    held_out = out_of_fold(identity, pose, episode, folds=5)
    assert np.abs(in_sample - pose).mean() < 0.05
    assert np.abs(held_out - pose).mean() > 0.15


def _dataset(root, episodes=10, length=6):
    features = {k: {"dtype": "video", "shape": [SIZE, SIZE, 3]} for k in keys.IMAGE_KEYS}
    features[keys.STATE] = {"dtype": "float32", "shape": [2]}
    features[keys.ENVIRONMENT_STATE] = {"dtype": "float32", "shape": [3]}
    features[keys.ACTION] = {"dtype": "float32", "shape": [2]}
    rng = np.random.default_rng(2)
    with LeRobotV3Writer(root, keys.FPS, features, video=LOSSLESS_VIDEO) as writer:
        for _ in range(episodes):
            pose = rng.uniform(0.1, 0.9, 3).astype(np.float32)
            for _ in range(length):
                image = _frame(pose)
                writer.add_frame({
                    keys.FRONT_IMAGE: image, keys.WRIST_IMAGE: image,
                    keys.STATE: np.zeros(2, np.float32), keys.ENVIRONMENT_STATE: pose,
                    keys.ACTION: np.zeros(2, np.float32),
                })  # fmt: skip
            writer.save_episode("Take it.")
    return root


def test_the_training_copy_holds_the_estimates_and_the_readout(tmp_path):
    source = _dataset(tmp_path / "source")
    summary = write_estimated_pose_dataset(source, tmp_path / "copy", ENCODER, folds=5)
    copy, original = LeRobotV3Dataset(tmp_path / "copy"), LeRobotV3Dataset(source)
    estimated = copy.frames()[keys.ENVIRONMENT_STATE]
    recorded = original.frames()[keys.ENVIRONMENT_STATE]
    assert not np.array_equal(estimated, recorded)  # replaced...
    assert np.abs(estimated - recorded).max() < 0.02  # ...by what the pixels spell (1/255)
    np.testing.assert_array_equal(copy.frames()[keys.STATE], original.frames()[keys.STATE])
    np.testing.assert_array_equal(
        copy.episode(3)[keys.FRONT_IMAGE], original.episode(3)[keys.FRONT_IMAGE]
    )
    assert copy.stats is None or keys.ENVIRONMENT_STATE not in copy.stats  # recomputed on use
    assert summary["frames"] == 60 and summary["out_of_fold_position_error_cm"]["median"] < 1
    readout = PoseReadout.load(tmp_path / "copy" / READOUT_FILE)
    cells = np.concatenate([ENCODER.encode(original.episode(0)[k][:1]).reshape(1, -1)
                            for k in (keys.FRONT_IMAGE, keys.WRIST_IMAGE)], axis=1)  # fmt: skip
    np.testing.assert_allclose(readout(cells)[0], recorded[0], atol=0.02)


class _Env:
    def reset(self, seed=None):
        self.pose = np.array([0.2, 0.5, 0.7])
        image = _frame(self.pose)
        obs = {keys.FRONT_IMAGE: image, keys.WRIST_IMAGE: image,
               keys.ENVIRONMENT_STATE: np.full(3, 99.0)}  # fmt: skip
        return obs, {"success": False}


def test_the_evaluation_env_reports_the_estimate_not_the_truth(tmp_path):
    source = _dataset(tmp_path / "source")
    write_estimated_pose_dataset(source, tmp_path / "copy", ENCODER, folds=5)
    env = EstimatedPoseEnv(_Env(), PoseReadout.load(tmp_path / "copy" / READOUT_FILE), ENCODER)
    obs, info = env.reset(seed=0)
    assert info == {"success": False}
    assert obs[keys.ENVIRONMENT_STATE] == pytest.approx([0.2, 0.5, 0.7], abs=0.02)
