"""Reading a dataset laid out the way `lerobot-record` writes it, built here by hand from
LeRobot's v3 schema (not by our writer): several episodes share one data file, one episode
file and one mp4 per camera (addressed by from/to timestamps); array features use the
`datasets` extension types; tasks.parquet is pandas-written with "task" as its index."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tacvla import keys
from tacvla.data.lerobot_v3 import LeRobotV3Dataset
from tacvla.data.video import encode_video

LENGTHS = [4, 6, 5]
TASKS = ["pick the cube", "open the drawer"]
EPISODE_TASK = [1, 0, 1]
SIZE = 32


class _DatasetsArray2D(pa.ExtensionType):
    """What `datasets.Array2D` puts in the file (its extension name and JSON metadata)."""

    def __init__(self, shape, dtype):
        self.shape, self.dtype_name = shape, dtype
        super().__init__(
            pa.list_(pa.list_(pa.float32())), "datasets.features.features.Array2DExtensionType"
        )

    def __arrow_ext_serialize__(self):
        return json.dumps((list(self.shape), self.dtype_name)).encode()

    @classmethod
    def __arrow_ext_deserialize__(cls, storage_type, serialized):
        return cls(*json.loads(serialized))


def _grey(frame_in_dataset):
    return 30 + 9 * frame_in_dataset


@pytest.fixture
def lerobot_dataset(tmp_path):
    root = tmp_path / "lerobot"
    for folder in ("meta/episodes/chunk-000", "data/chunk-000"):
        (root / folder).mkdir(parents=True)
    total = sum(LENGTHS)
    features = {
        keys.FRONT_IMAGE: {
            "dtype": "video",
            "shape": [SIZE, SIZE, 3],
            "names": ["height", "width", "channels"],
            "info": {"video.fps": 10, "video.codec": "av1", "has_audio": False},
        },
        keys.STATE: {"dtype": "float32", "shape": [2], "names": {"motors": ["x", "y"]}},
        keys.TACTILE: {"dtype": "float32", "shape": [15, 8], "names": None},
        keys.ACTION: {"dtype": "float32", "shape": [2], "names": ["vx", "vy"]},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    info = {
        "codebase_version": "v3.0", "robot_type": "so101_follower", "total_episodes": 3,
        "total_frames": total, "total_tasks": 2, "chunks_size": 1000,
        "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": 10,
        "splits": {"train": "0:3"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features,
    }  # fmt: skip
    (root / "meta/info.json").write_text(json.dumps(info, indent=4))

    episode_index = np.repeat(np.arange(3), LENGTHS)
    frame_index = np.concatenate([np.arange(n) for n in LENGTHS])
    tactile = np.arange(total * 120, dtype=np.float32).reshape(total, 15, 8)
    tactile_storage = pa.array(tactile.tolist(), pa.list_(pa.list_(pa.float32())))
    columns = {
        keys.STATE: pa.FixedSizeListArray.from_arrays(
            pa.array(np.stack([episode_index, frame_index], 1).reshape(-1).astype(np.float32)), 2
        ),
        keys.TACTILE: pa.ExtensionArray.from_storage(
            _DatasetsArray2D((15, 8), "float32"), tactile_storage
        ),
        keys.ACTION: pa.FixedSizeListArray.from_arrays(
            pa.array(np.repeat(np.arange(total, dtype=np.float32), 2)), 2
        ),
        "timestamp": pa.array((frame_index / 10).astype(np.float32)),
        "frame_index": pa.array(frame_index),
        "episode_index": pa.array(episode_index),
        "index": pa.array(np.arange(total)),
        "task_index": pa.array(np.repeat(EPISODE_TASK, LENGTHS)),
    }
    hf = {"info": {"features": {keys.TACTILE: {"shape": [15, 8], "dtype": "float32"}}}}
    table = pa.table(columns).replace_schema_metadata({"huggingface": json.dumps(hf)})
    pq.write_table(table, root / "data/chunk-000/file-000.parquet")

    video = root / "videos" / keys.FRONT_IMAGE / "chunk-000/file-000.mp4"
    video.parent.mkdir(parents=True)
    frames = np.stack([np.full((SIZE, SIZE, 3), _grey(i), np.uint8) for i in range(total)])
    encode_video(frames, video, fps=10)  # episodes back to back in one file

    starts = np.concatenate([[0], np.cumsum(LENGTHS)])
    rows = {
        "episode_index": [0, 1, 2],
        "tasks": [[TASKS[t]] for t in EPISODE_TASK],
        "length": LENGTHS,
        "data/chunk_index": [0, 0, 0],
        "data/file_index": [0, 0, 0],
        "dataset_from_index": starts[:-1].tolist(),
        "dataset_to_index": starts[1:].tolist(),
        f"videos/{keys.FRONT_IMAGE}/chunk_index": [0, 0, 0],
        f"videos/{keys.FRONT_IMAGE}/file_index": [0, 0, 0],
        f"videos/{keys.FRONT_IMAGE}/from_timestamp": (starts[:-1] / 10).tolist(),
        f"videos/{keys.FRONT_IMAGE}/to_timestamp": (starts[1:] / 10).tolist(),
        "meta/episodes/chunk_index": [0, 0, 0],
        "meta/episodes/file_index": [0, 0, 0],
        f"stats/{keys.FRONT_IMAGE}/mean": [np.full((3, 1, 1), 0.5).tolist()] * 3,
        f"stats/{keys.ACTION}/count": [[n] for n in LENGTHS],
    }
    pq.write_table(pa.table(rows), root / "meta/episodes/chunk-000/file-000.parquet")

    pandas_meta = {"index_columns": ["task"], "columns": []}
    tasks = pa.table(
        {"task_index": pa.array([0, 1]), "task": pa.array(TASKS, pa.large_string())}
    ).replace_schema_metadata({"pandas": json.dumps(pandas_meta)})
    pq.write_table(tasks, root / "meta/tasks.parquet")
    stats = {keys.ACTION: {"mean": [5.0, 5.0], "count": [total]}}
    (root / "meta/stats.json").write_text(json.dumps(stats))
    return root


def test_reads_lerobot_written_layout(lerobot_dataset):
    dataset = LeRobotV3Dataset(lerobot_dataset)
    assert dataset.num_episodes == 3 and dataset.num_frames == sum(LENGTHS)
    assert dataset.tasks == TASKS
    assert dataset.video_keys == [keys.FRONT_IMAGE]
    assert dataset.features[keys.TACTILE]["shape"] == (15, 8)
    np.testing.assert_array_equal(dataset.stats[keys.ACTION]["mean"], [5.0, 5.0])
    np.testing.assert_array_equal(dataset.episode_stats(2)[keys.ACTION]["count"], [5])
    start = 0
    for episode, length in enumerate(LENGTHS):
        data = dataset.episode(episode)
        assert data["task"] == TASKS[EPISODE_TASK[episode]]
        np.testing.assert_array_equal(data[keys.STATE][:, 1], np.arange(length))
        assert set(data[keys.STATE][:, 0]) == {episode}
        np.testing.assert_array_equal(data[keys.ACTION][:, 0], np.arange(start, start + length))
        assert data[keys.TACTILE][0, 0, 0] == start * 120 and data[keys.TACTILE][0, 14, 7] == (
            start * 120 + 119
        )
        # The episode's frames come from its own stretch of the shared mp4.
        grey = data[keys.FRONT_IMAGE][:, SIZE // 2, SIZE // 2, 0].astype(int)
        assert np.abs(grey - _grey(np.arange(start, start + length))).max() <= 6
        start += length


def test_rejects_other_versions(lerobot_dataset):
    info = json.loads((lerobot_dataset / "meta/info.json").read_text())
    info["codebase_version"] = "v2.1"
    (lerobot_dataset / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"v2\.1"):
        LeRobotV3Dataset(lerobot_dataset)
