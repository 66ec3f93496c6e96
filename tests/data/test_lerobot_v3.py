import json
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import synthetic_features, synthetic_frame, write_synthetic

from tacvla import keys
from tacvla.data.lerobot_v3 import LeRobotV3Dataset, LeRobotV3Writer

VIDEO_TOLERANCE = 6  # grey levels: SVT-AV1 at CRF 30 on flat frames


def test_round_trip_is_exact_for_parquet_and_close_for_video(synthetic_dataset):
    dataset = LeRobotV3Dataset(synthetic_dataset)
    assert dataset.num_episodes == 3 and dataset.num_frames == 16
    assert dataset.tasks == ["task zero", "task one"]
    for episode, length in enumerate([5, 8, 3]):
        data = dataset.episode(episode)
        assert data["task"] == ["task zero", "task one"][episode % 2]
        expected = [synthetic_frame(episode, f, point_cloud=True) for f in range(length)]
        for key in (keys.STATE, keys.TACTILE, keys.ACTION, keys.POINT_CLOUD):
            np.testing.assert_array_equal(data[key], np.stack([e[key] for e in expected]))
        for key in keys.IMAGE_KEYS:
            recorded = np.stack([e[key] for e in expected]).astype(int)
            assert data[key].shape == recorded.shape and data[key].dtype == np.uint8
            assert np.abs(data[key].astype(int) - recorded).max() <= VIDEO_TOLERANCE
        np.testing.assert_array_equal(data["frame_index"], np.arange(length))
        np.testing.assert_allclose(data["timestamp"], np.arange(length) / keys.FPS, atol=1e-6)
        assert set(data["episode_index"]) == {episode}
    np.testing.assert_array_equal(dataset.frames()["index"], np.arange(16))


def test_metadata_follows_lerobot_v3(synthetic_dataset):
    info = json.loads((synthetic_dataset / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 16, 2)
    assert info["splits"] == {"train": "0:3"} and info["fps"] == keys.FPS
    assert info["robot_type"] == "fake"
    for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert info["features"][name]["shape"] == [1]
    video = info["features"][keys.FRONT_IMAGE]
    assert video["info"]["video.codec"] == "av1" and video["info"]["video.pix_fmt"] == "yuv420p"
    rows = pq.read_table(synthetic_dataset / "meta/episodes/chunk-000/file-001.parquet")
    row = rows.to_pylist()[0]
    assert row["episode_index"] == 1 and row["length"] == 8 and row["tasks"] == ["task one"]
    assert (row["dataset_from_index"], row["dataset_to_index"]) == (5, 13)
    assert row[f"videos/{keys.FRONT_IMAGE}/to_timestamp"] == pytest.approx(0.8)
    assert np.shape(row[f"stats/{keys.FRONT_IMAGE}/mean"]) == (3, 1, 1)
    assert np.shape(row[f"stats/{keys.TACTILE}/q99"]) == (15, 8)
    # the frame parquet carries the `datasets` schema LeRobot loads it with
    schema = pq.read_schema(synthetic_dataset / "data/chunk-000/file-000.parquet")
    hf = json.loads(schema.metadata[b"huggingface"])["info"]["features"]
    assert hf[keys.TACTILE] == {"shape": [15, 8], "dtype": "float32", "_type": "Array2D"}
    assert hf[keys.STATE]["_type"] == "List" and hf[keys.STATE]["length"] == 4
    assert keys.FRONT_IMAGE not in schema.names
    tasks = pq.read_table(synthetic_dataset / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    stats = json.loads((synthetic_dataset / "meta/stats.json").read_text())
    assert stats[keys.ACTION]["count"] == [16]
    assert np.shape(stats[keys.WRIST_IMAGE]["std"]) == (3, 1, 1)


def test_resume_appends_with_continuing_indices(tmp_path):
    root = tmp_path / "ds"
    write_synthetic(root, [4, 2], tasks=["a"])
    LeRobotV3Dataset(root).video(keys.FRONT_IMAGE, cache=True)  # the cache for 2 episodes
    write_synthetic(root, [3], tasks=["b", "a"], first_episode=2)  # episode 2 -> task "b"
    dataset = LeRobotV3Dataset(root)
    assert len(dataset.video(keys.FRONT_IMAGE, cache=True)) == 9
    assert len(list((root / ".tacvla_cache").glob(f"{keys.FRONT_IMAGE}-*"))) == 1
    assert dataset.num_episodes == 3 and dataset.tasks == ["a", "b"]
    assert dataset.episodes[2]["dataset_from_index"] == 6
    np.testing.assert_array_equal(dataset.frames()["index"], np.arange(9))
    np.testing.assert_array_equal(dataset.episode(2)[keys.ACTION][:, 1], np.arange(3))
    assert dataset.episode(2)["task"] == "b"


def test_resume_rejects_different_features(tmp_path):
    root = tmp_path / "ds"
    write_synthetic(root, [2])
    features = synthetic_features()
    features[keys.STATE] = {"dtype": "float32", "shape": [5]}
    with pytest.raises(ValueError, match=r"observation\.state"):
        LeRobotV3Writer(root, keys.FPS, features)


def test_add_frame_names_the_bad_key(tmp_path):
    writer = LeRobotV3Writer(tmp_path / "ds", keys.FPS, synthetic_features())
    frame = synthetic_frame(0, 0)
    with pytest.raises(ValueError, match=r"observation.tactile.*\(15, 8\)"):
        writer.add_frame({**frame, keys.TACTILE: np.zeros((8, 15), np.float32)})
    with pytest.raises(ValueError, match=r"action.*float32.*float64"):
        writer.add_frame({**frame, keys.ACTION: frame[keys.ACTION].astype(np.float64)})
    with pytest.raises(KeyError, match=r"observation\.state"):
        writer.add_frame({k: v for k, v in frame.items() if k != keys.STATE})
    with pytest.raises(ValueError, match="no frames"):
        writer.save_episode("x")


_CRASHING_WRITER = """
import sys, time
sys.path.insert(0, {tests!r})
from conftest import synthetic_features, synthetic_frame
from tacvla import keys
from tacvla.data.lerobot_v3 import LeRobotV3Writer
writer = LeRobotV3Writer({root!r}, keys.FPS, synthetic_features(), robot_type="fake")
for episode in range(2):
    for frame in range(4):
        writer.add_frame(synthetic_frame(episode, frame))
    writer.save_episode("task")
frame = 0
while True:  # an episode that never ends: the parent kills us in the middle of it
    writer.add_frame(synthetic_frame(2, frame))
    frame += 1
    if frame == 3:
        print("recording", flush=True)
    time.sleep(0.01)
"""


def test_killed_writer_leaves_a_readable_dataset_that_resumes(tmp_path):
    root = tmp_path / "ds"
    script = _CRASHING_WRITER.format(tests=str(Path(__file__).parent), root=str(root))
    process = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(script)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert process.stdout.readline().strip() == "recording"
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)
    dataset = LeRobotV3Dataset(root)
    assert dataset.num_episodes == 2 and dataset.num_frames == 8

    # A crash inside save_episode can leave files no episode row names: the reader ignores
    # them and a resuming writer deletes them.
    orphan = root / "data/chunk-000/file-002.parquet"
    orphan.write_bytes((root / "data/chunk-000/file-000.parquet").read_bytes())
    partial = root / "videos" / keys.FRONT_IMAGE / "chunk-000/file-002.mp4.partial"
    partial.write_bytes(b"half a video")
    assert LeRobotV3Dataset(root).num_frames == 8
    write_synthetic(root, [5], tasks=["task"], first_episode=2)
    assert not partial.exists()
    dataset = LeRobotV3Dataset(root)
    assert dataset.num_episodes == 3 and dataset.num_frames == 13
    np.testing.assert_array_equal(dataset.episode(2)[keys.ACTION][:, 1], np.arange(5))
