"""Small synthetic datasets whose every value says where it came from."""

from pathlib import Path

import numpy as np
import pytest

from tacvla import keys
from tacvla.data.lerobot_v3 import LeRobotV3Writer

IMAGE_SIZE = 32
STATE_DIM = 4
ACTION_DIM = 3


def synthetic_features(point_cloud: bool = False) -> dict:
    features = {
        key: {"dtype": "video", "shape": [IMAGE_SIZE, IMAGE_SIZE, 3], "names": None}
        for key in keys.IMAGE_KEYS
    }
    features[keys.STATE] = {"dtype": "float32", "shape": [STATE_DIM], "names": None}
    features[keys.TACTILE] = {"dtype": "float32", "shape": list(keys.TACTILE_SHAPE)}
    features[keys.ACTION] = {"dtype": "float32", "shape": [ACTION_DIM], "names": None}
    if point_cloud:
        features[keys.POINT_CLOUD] = {"dtype": "float32", "shape": [16, 3], "names": None}
    return features


def synthetic_frame(episode: int, frame: int, point_cloud: bool = False) -> dict:
    """state = (episode, frame, 7, frame / 10): the third dimension is constant on purpose;
    action = (episode, frame, -frame); images are flat grey levels that vary with the frame
    (lossy video keeps flat regions within a few levels)."""
    rng = np.random.default_rng(1000 * episode + frame)
    grey = 40 + 5 * frame + 20 * episode
    data = {
        keys.FRONT_IMAGE: np.full((IMAGE_SIZE, IMAGE_SIZE, 3), grey % 256, np.uint8),
        keys.WRIST_IMAGE: np.full((IMAGE_SIZE, IMAGE_SIZE, 3), (255 - grey) % 256, np.uint8),
        keys.STATE: np.array([episode, frame, 7.0, frame / 10], np.float32),
        keys.TACTILE: rng.random(keys.TACTILE_SHAPE, dtype=np.float32) * 255,
        keys.ACTION: np.array([episode, frame, -frame], np.float32),
    }
    if point_cloud:
        data[keys.POINT_CLOUD] = rng.standard_normal((16, 3)).astype(np.float32)
    return data


def write_synthetic(
    root: Path,
    lengths: list[int],
    tasks: list[str] | None = None,
    point_cloud: bool = False,
    first_episode: int = 0,
) -> None:
    """Append episodes of the given lengths (episode e uses task tasks[e % len(tasks)])."""
    tasks = tasks or ["do the thing"]
    features = synthetic_features(point_cloud)
    with LeRobotV3Writer(root, keys.FPS, features, robot_type="fake") as writer:
        for offset, length in enumerate(lengths):
            episode = first_episode + offset
            for frame in range(length):
                writer.add_frame(synthetic_frame(episode, frame, point_cloud))
            writer.save_episode(tasks[episode % len(tasks)])


@pytest.fixture
def synthetic_dataset(tmp_path) -> Path:
    root = tmp_path / "synthetic"
    write_synthetic(root, [5, 8, 3], tasks=["task zero", "task one"], point_cloud=True)
    return root
