"""Reading and writing LeRobot dataset v3.0 folders with pyarrow and PyAV (no `lerobot`).

Layout (what `lerobot-record` produces):

    meta/info.json                          codebase_version "v3.0", fps, features, templates
    meta/stats.json                         {feature: {min, max, mean, std, q01..q99, count}}
    meta/tasks.parquet                      task_index + task (pandas index column "task")
    meta/episodes/chunk-XXX/file-XXX.parquet  one row per episode: length, tasks, file indices,
                                            dataset_from/to_index, videos/<key>/from/to_timestamp,
                                            stats/<key>/<stat>
    data/chunk-XXX/file-XXX.parquet         frames: features + timestamp, frame_index,
                                            episode_index, index, task_index
    videos/<key>/chunk-XXX/file-XXX.mp4     frames of one or more episodes back to back

The reader accepts any file rotation (many episodes per file, addressed by the episode rows).
The writer gives every episode its own data, video and episode-row files (the format allows
it: file indices are free), which makes recording crash-safe with no rewriting: files are
written under a temporary name and renamed, the episode row last; a folder read at any
moment holds only complete episodes, and files a crash left without an episode row are
ignored by the reader and deleted when a writer resumes.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from tacvla.atomic_files import TEMPORARY_SUFFIX, write_atomic
from tacvla.data.arrow_features import DEFAULT_FEATURES, frames_table, from_arrow
from tacvla.data.stats import (
    Stats,
    aggregate_stats,
    compute_stats,
    feature_stats,
    stats_from_json,
    stats_to_json,
)
from tacvla.data.video import VideoEncoding, decode_video, encode_video, video_duration, video_info

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder (LeRobot's default)
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
DECODE_CACHE_DIR = ".tacvla_cache"  # decoded frames; outside LeRobot's data/ and videos/


def _read_json(path: Path) -> Any:
    """`path` parsed; a damaged file is a ValueError that names it (json's own does not)."""
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc


def _save_npy(path: Path, array: np.ndarray) -> None:
    with path.open("wb") as file:  # a file object: np.save would append ".npy" to a name
        np.save(file, array)


def _write_json(path: Path, data: Any) -> None:
    def write(tmp: Path) -> None:
        tmp.write_text(json.dumps(data, indent=4) + "\n")

    write_atomic(path, write)


def _write_tasks(path: Path, tasks: list[str]) -> None:
    # pandas metadata makes `pd.read_parquet` restore "task" as the index, which LeRobot's
    # `get_task_index` looks tasks up in.
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None},
        ],
    }  # fmt: skip
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": tasks})
    table = table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})
    write_atomic(path, lambda tmp: pq.write_table(table, tmp))


def _chunk_file(counter: int) -> dict[str, int]:
    return {"chunk_index": counter // CHUNKS_SIZE, "file_index": counter % CHUNKS_SIZE}


def _unflatten_episode_stats(row: Mapping[str, Any]) -> Stats:
    stats: Stats = {}
    for column, value in row.items():
        if column.startswith("stats/"):
            key, name = column[len("stats/") :].rsplit("/", 1)
            stats.setdefault(key, {})[name] = np.atleast_1d(np.asarray(value))
    return stats


class LeRobotV3Dataset:
    """A LeRobot v3.0 dataset folder, read into numpy.

    Attributes: `info` (info.json), `fps`, `features` (key -> {dtype, shape, names, ...}),
    `tasks` (list[str] by task_index), `episodes` (episode rows without stats, in order),
    `stats` (stats.json as numpy, or None), `num_episodes`, `num_frames`.
    Frames of all episodes are laid out episode after episode; `episode_range(i)` gives the
    rows of the i-th episode in `frames()` and `video(key)`.
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)
        info_path = self.root / INFO_PATH
        if not info_path.exists():
            raise FileNotFoundError(f"{self.root} is not a LeRobot dataset: no {INFO_PATH}")
        self.info: dict[str, Any] = _read_json(info_path)
        if not isinstance(self.info, dict):
            raise ValueError(f"{info_path}: expected a JSON object, got {type(self.info).__name__}")
        version = self.info.get("codebase_version")
        if version != CODEBASE_VERSION:
            raise ValueError(f"{info_path}: codebase_version {version!r}, expected 'v3.0'")
        missing = [key for key in ("fps", "features", "data_path") if key not in self.info]
        if missing or not isinstance(self.info["features"], dict):
            raise ValueError(f"{info_path}: expected fps, features (an object) and data_path")
        self.fps: int = int(self.info["fps"])
        self.features: dict[str, dict[str, Any]] = self.info["features"]
        for feature in self.features.values():
            feature["shape"] = tuple(feature["shape"])
        self.video_keys = [k for k, ft in self.features.items() if ft["dtype"] == "video"]
        tasks_path = self.root / TASKS_PATH
        self.tasks: list[str] = []
        if tasks_path.exists():
            table = pq.read_table(tasks_path).to_pydict()
            by_index = dict(zip(table["task_index"], table["task"], strict=True))
            self.tasks = [by_index[i] for i in range(len(by_index))]
        self._episode_rows = self._read_episode_rows()
        self.episodes = [
            {k: v for k, v in row.items() if not k.startswith("stats/")}
            for row in self._episode_rows
        ]
        stats_path = self.root / STATS_PATH
        self.stats: Stats | None = (
            stats_from_json(_read_json(stats_path)) if stats_path.exists() else None
        )
        lengths = [int(ep["length"]) for ep in self.episodes]
        self._starts = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        self._frames: dict[str, np.ndarray] | None = None
        self._decoded: tuple[Path, np.ndarray, np.ndarray] | None = None  # last mp4 decoded

    def _read_episode_rows(self) -> list[dict[str, Any]]:
        rows: list[dict[str, Any]] = []
        for path in sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
            rows.extend(pq.read_table(path).to_pylist())
        rows.sort(key=lambda row: row["episode_index"])
        indices = [row["episode_index"] for row in rows]
        if indices != list(range(len(rows))):
            raise ValueError(f"{self.root}: episode indices are not 0..{len(rows) - 1}: {indices}")
        return rows

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    @property
    def num_frames(self) -> int:
        return int(self._starts[-1])

    def episode_range(self, episode_index: int) -> tuple[int, int]:
        """(start, stop) rows of an episode in `frames()` and `video()`."""
        return int(self._starts[episode_index]), int(self._starts[episode_index + 1])

    def episode_stats(self, episode_index: int) -> Stats:
        """The per-episode stats stored in the episode row (`stats/<key>/<stat>` columns)."""
        return _unflatten_episode_stats(self._episode_rows[episode_index])

    def frames(self) -> dict[str, np.ndarray]:
        """Every parquet feature of every episode: key -> (N, *shape) ((N,) for shape (1,))."""
        if self._frames is None:
            self._frames = self._load_frames()
        return self._frames

    def _load_frames(self) -> dict[str, np.ndarray]:
        keys = [k for k, ft in self.features.items() if ft["dtype"] not in ("video", "image")]
        files = sorted({(ep["data/chunk_index"], ep["data/file_index"]) for ep in self.episodes})
        parts: dict[str, list[np.ndarray]] = {key: [] for key in keys}
        for chunk_index, file_index in files:
            path = self.root / self.info["data_path"].format(
                chunk_index=chunk_index, file_index=file_index
            )
            table = pq.read_table(path)
            missing = [key for key in keys if key not in table.column_names]
            if missing:
                raise KeyError(f"{path} lacks columns {missing} declared in {INFO_PATH}")
            for key in keys:
                parts[key].append(from_arrow(table[key], self.features[key]))
        columns = {key: np.concatenate(chunks) for key, chunks in parts.items()}
        # Keep only rows that belong to an episode row, in episode order (a crash can leave a
        # data file whose episode row was never written).
        order = np.argsort(columns["index"], kind="stable")
        sorted_index = columns["index"][order]
        rows = []
        for ep in self.episodes:
            lo = np.searchsorted(sorted_index, ep["dataset_from_index"])
            hi = np.searchsorted(sorted_index, ep["dataset_to_index"])
            if hi - lo != ep["length"]:
                raise ValueError(
                    f"{self.root}: episode {ep['episode_index']} has {hi - lo} frames in data/, "
                    f"its episode row says {ep['length']}"
                )
            rows.append(order[lo:hi])
        selected = np.concatenate(rows) if rows else np.zeros(0, np.int64)
        return {key: values[selected] for key, values in columns.items()}

    def video(self, key: str, cache: bool = False) -> np.ndarray:
        """Decoded frames of video feature `key` for all episodes: (N, H, W, 3) uint8.

        With `cache`, decoded once into `<root>/.tacvla_cache/` and memory-mapped afterwards
        (training asks for it: seeking in mp4 files per sample would be far too slow); without,
        decoded into memory and nothing is written into the dataset folder."""
        if key not in self.video_keys:
            raise KeyError(f"{key!r} is not a video feature of {self.root}: {self.video_keys}")
        height, width, channels = self.features[key]["shape"]
        name = f"{key}-{self.num_episodes}ep-{self.num_frames}frames.npy"
        cache_file = self.root / DECODE_CACHE_DIR / name
        if not cache or not cache_file.exists():
            frames = np.empty((self.num_frames, height, width, channels), np.uint8)
            for i in tqdm(range(self.num_episodes), desc=f"decoding {key}", leave=False):
                start, stop = self.episode_range(i)
                frames[start:stop] = self.episode_video(key, i)
            if not cache:
                return frames
            write_atomic(cache_file, lambda tmp: _save_npy(tmp, frames))
            for stale in cache_file.parent.glob(f"{key}-*ep-*frames.npy"):  # before a resume
                if stale != cache_file:
                    stale.unlink()
        return np.load(cache_file, mmap_mode="r")

    def episode_video(self, key: str, episode_index: int) -> np.ndarray:
        """Decoded frames of video feature `key` for one episode: (T, H, W, 3) uint8."""
        ep = self.episodes[episode_index]
        path = self.root / self.info["video_path"].format(
            video_key=key,
            chunk_index=ep[f"videos/{key}/chunk_index"],
            file_index=ep[f"videos/{key}/file_index"],
        )
        if self._decoded is None or self._decoded[0] != path:
            self._decoded = (path, *decode_video(path))
        _, frames, timestamps = self._decoded
        # Frame k of the episode is shown at from_timestamp + k / fps (LeRobot's addressing);
        # half a frame of tolerance absorbs the container's timestamp rounding.
        tolerance = 0.5 / self.fps
        wanted = ep[f"videos/{key}/from_timestamp"] + np.arange(ep["length"]) / self.fps
        nearest = np.searchsorted(timestamps, wanted - tolerance).clip(max=len(timestamps) - 1)
        if np.abs(timestamps[nearest] - wanted).max() > tolerance:
            raise ValueError(
                f"{path}: episode {episode_index} needs frames at {wanted[0]:.3f}-"
                f"{wanted[-1]:.3f} s, the file holds {timestamps[0]:.3f}-{timestamps[-1]:.3f} s"
            )
        return frames[nearest]

    def episode(self, episode_index: int) -> dict[str, Any]:
        """One episode: every feature (videos decoded) as (T, ...) arrays, plus `task`."""
        start, stop = self.episode_range(episode_index)
        data: dict[str, Any] = {key: v[start:stop] for key, v in self.frames().items()}
        for key in self.video_keys:
            data[key] = self.episode_video(key, episode_index)
        data["task"] = self.tasks[int(data["task_index"][0])]
        return data


def _check_features(features: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    checked: dict[str, dict[str, Any]] = {}
    for key, feature in features.items():
        if key in DEFAULT_FEATURES:
            raise ValueError(f"feature {key!r} is added by the writer itself; remove it")
        if "dtype" not in feature or "shape" not in feature:
            raise ValueError(f"feature {key!r} needs 'dtype' and 'shape', got {dict(feature)}")
        shape = [int(s) for s in feature["shape"]]
        if feature["dtype"] == "video" and (len(shape) != 3 or shape[2] != 3):
            raise ValueError(f"video feature {key!r} must have shape (H, W, 3), got {shape}")
        if feature["dtype"] != "video":
            np.dtype(feature["dtype"])  # raises on an unknown dtype name
        checked[key] = {"dtype": feature["dtype"], "shape": shape, "names": feature.get("names")}
    return checked


def _checked_extra_info(extra_info: Mapping[str, Any]) -> dict[str, Any]:
    # Extra top-level keys of info.json (LeRobot's readers ignore unknown ones) must not
    # shadow the format's own.
    reserved = {"codebase_version", "fps", "features", "total_episodes", "total_frames"}
    clash = sorted(set(extra_info) & reserved)
    if clash:
        raise ValueError(f"extra_info must not set the format's own keys {clash}")
    return dict(extra_info)


class LeRobotV3Writer:
    """Records episodes into a LeRobot v3.0 folder; reopening an existing folder appends.

    `features`: key -> {"dtype": "video" | numpy dtype name, "shape": [...], "names": ...};
    the bookkeeping columns (timestamp, frame_index, ...) are added here. `extra_info` adds
    namespaced top-level keys to `meta/info.json` (e.g. `{"tacvla": {...}}`). Use as a context
    manager, or call `finalize()` at the end to replace the running stats by exact ones.
    """

    def __init__(
        self,
        root: str | Path,
        fps: int,
        features: Mapping[str, Mapping[str, Any]],
        robot_type: str | None = None,
        video: VideoEncoding | None = None,
        extra_info: Mapping[str, Any] | None = None,
    ):
        self.root = Path(root)
        self.video_encoding = video or VideoEncoding()
        user_features = _check_features(features)
        self._user_keys = list(user_features)
        self._video_keys = [k for k, ft in user_features.items() if ft["dtype"] == "video"]
        self._buffer: dict[str, list[np.ndarray]] = {key: [] for key in self._user_keys}
        self._episode_stats: list[Stats] = []
        if (self.root / INFO_PATH).exists():
            self._resume(fps, user_features)
            self._merge_extra_info(dict(extra_info or {}))
        else:
            self.info: dict[str, Any] = {
                "codebase_version": CODEBASE_VERSION,
                "robot_type": robot_type,
                "total_episodes": 0,
                "total_frames": 0,
                "total_tasks": 0,
                "chunks_size": CHUNKS_SIZE,
                "data_files_size_in_mb": 100,
                "video_files_size_in_mb": 200,
                "fps": fps,
                "splits": {},
                "data_path": DATA_PATH,
                "video_path": VIDEO_PATH if self._video_keys else None,
                "features": {**user_features, **DEFAULT_FEATURES},
                **_checked_extra_info(extra_info or {}),
            }
            self.tasks: list[str] = []
            _write_json(self.root / INFO_PATH, self.info)

    def _resume(self, fps: int, user_features: dict[str, dict[str, Any]]) -> None:
        existing = LeRobotV3Dataset(self.root)
        if existing.fps != fps:
            raise ValueError(f"{self.root} was recorded at {existing.fps} fps, not {fps}")
        for key, feature in {**user_features, **DEFAULT_FEATURES}.items():
            old = existing.features.get(key)
            if (
                old is None
                or old["dtype"] != feature["dtype"]
                or list(old["shape"]) != list(feature["shape"])
            ):
                raise ValueError(
                    f"{self.root}: feature {key!r} is {old and (old['dtype'], list(old['shape']))}"
                    f" on disk, the writer was given {(feature['dtype'], feature['shape'])}"
                )
        extra = set(existing.features) - set(user_features) - set(DEFAULT_FEATURES)
        if extra:
            raise ValueError(f"{self.root} has features {sorted(extra)} the writer was not given")
        self.info = existing.info
        for feature in self.info["features"].values():
            feature["shape"] = list(feature["shape"])
        self.tasks = existing.tasks
        self._episode_stats = [existing.episode_stats(i) for i in range(existing.num_episodes)]
        self._remove_orphans(existing)
        if (self.info["total_episodes"], self.info["total_frames"]) != (
            existing.num_episodes,
            existing.num_frames,
        ):  # a crash between the episode row and info.json
            self._update_totals(existing.num_frames)

    def _merge_extra_info(self, extra_info: dict[str, Any]) -> None:
        # A dataset recorded before a key existed gets it; one that holds another value was
        # recorded under other conditions and must not be extended.
        for key, value in _checked_extra_info(extra_info).items():
            if key in self.info and self.info[key] != value:
                raise ValueError(
                    f"{self.root}: {INFO_PATH} has {key}={self.info[key]!r}, the writer was "
                    f"given {value!r}; record into another folder"
                )
        if any(key not in self.info for key in extra_info):
            self.info.update(extra_info)
            _write_json(self.root / INFO_PATH, self.info)

    def _remove_orphans(self, existing: LeRobotV3Dataset) -> None:
        """Delete files a crash left behind: temporaries, and files no episode row names."""
        for stale in self.root.rglob(f"*{TEMPORARY_SUFFIX}"):
            stale.unlink()
        referenced = set()
        for ep in existing.episodes:
            referenced.add(self._path(DATA_PATH, ep, "data"))
            referenced.add(self._path(EPISODES_PATH, ep, "meta/episodes"))
            for key in self._video_keys:
                referenced.add(self._path(VIDEO_PATH, ep, f"videos/{key}", video_key=key))
        for folder in ("data", "meta/episodes", "videos"):
            for path in (self.root / folder).rglob("file-*"):
                if path not in referenced:
                    path.unlink()

    def _path(self, template: str, ep: Mapping[str, Any], prefix: str, **extra: str) -> Path:
        return self.root / template.format(
            chunk_index=ep[f"{prefix}/chunk_index"], file_index=ep[f"{prefix}/file_index"], **extra
        )

    @property
    def num_episodes(self) -> int:
        return int(self.info["total_episodes"])

    def add_frame(self, frame: Mapping[str, Any]) -> None:
        """Buffer one frame (every feature key; extra keys are ignored). Nothing reaches the
        disk before `save_episode`, so an interrupted episode leaves no trace."""
        values = {}
        for key in self._user_keys:  # validate everything before buffering anything
            if key not in frame:
                raise KeyError(f"frame lacks feature {key!r}; it has {sorted(frame)}")
            feature = self.info["features"][key]
            value = np.asarray(frame[key])
            dtype = np.uint8 if feature["dtype"] == "video" else np.dtype(feature["dtype"])
            if value.shape != tuple(feature["shape"]):
                raise ValueError(
                    f"{key}: expected shape {tuple(feature['shape'])}, got {value.shape}"
                )
            if value.dtype != dtype:
                raise ValueError(f"{key}: expected dtype {np.dtype(dtype)}, got {value.dtype}")
            if value.dtype.kind == "f" and not np.isfinite(value).all():
                raise ValueError(f"{key}: non-finite values")
            values[key] = value.copy()
        for key, value in values.items():
            self._buffer[key].append(value)

    def clear_episode(self) -> None:
        """Drop the frames buffered for the episode in progress."""
        self._buffer = {key: [] for key in self._user_keys}

    def save_episode(self, task: str, extra: Mapping[str, int | float | str] | None = None) -> int:
        """Write the buffered frames as one episode with prompt `task`; returns its index.
        `extra` adds columns to the episode row (LeRobot keeps unknown columns; namespace
        them, e.g. `tacvla/seed`, and give every episode the same ones)."""
        length = len(self._buffer[self._user_keys[0]])
        if length == 0:
            raise ValueError("save_episode called with no frames added")
        episode_index, start = self.num_episodes, int(self.info["total_frames"])
        if task not in self.tasks:
            self.tasks.append(task)
            _write_tasks(self.root / TASKS_PATH, self.tasks)
        columns = {key: np.stack(values) for key, values in self._buffer.items()}
        columns["timestamp"] = (np.arange(length) / self.info["fps"]).astype(np.float32)
        columns["frame_index"] = np.arange(length)
        columns["episode_index"] = np.full(length, episode_index)
        columns["index"] = np.arange(start, start + length)
        columns["task_index"] = np.full(length, self.tasks.index(task))
        features = self.info["features"]
        stats = {key: feature_stats(columns[key], features[key]) for key in features}

        location = _chunk_file(episode_index)  # one file of each kind per episode
        row: dict[str, Any] = {"episode_index": episode_index, "tasks": [task], "length": length}
        row.update({f"data/{k}": v for k, v in location.items()})
        row.update(dataset_from_index=start, dataset_to_index=start + length)
        for key in self._video_keys:
            path = self.root / VIDEO_PATH.format(video_key=key, **location)
            write_atomic(path, partial(self._encode, columns[key]))
            row.update({f"videos/{key}/{k}": v for k, v in location.items()})
            row[f"videos/{key}/from_timestamp"] = 0.0
            row[f"videos/{key}/to_timestamp"] = video_duration(path)
            if "info" not in features[key]:
                features[key]["info"] = video_info(path, self.video_encoding)
        table = frames_table(columns, features)
        write_atomic(
            self.root / DATA_PATH.format(**location), lambda tmp: pq.write_table(table, tmp)
        )
        row.update({f"meta/episodes/{k}": v for k, v in location.items()})
        row.update(extra or {})
        for key, feature_stat in stats.items():
            row.update({f"stats/{key}/{name}": v.tolist() for name, v in feature_stat.items()})
        episode_table = pa.Table.from_pylist([row])
        # The episode row is the commit point: before it lands the episode does not exist.
        write_atomic(
            self.root / EPISODES_PATH.format(**location),
            lambda tmp: pq.write_table(episode_table, tmp),
        )
        self._episode_stats.append(stats)
        self._update_totals(start + length)
        self.clear_episode()
        return episode_index

    def _encode(self, frames: np.ndarray, path: Path) -> None:
        encode_video(frames, path, self.info["fps"], self.video_encoding)

    def _update_totals(self, total_frames: int) -> None:
        self.info["total_episodes"] = len(self._episode_stats)
        self.info["total_frames"] = total_frames
        self.info["total_tasks"] = len(self.tasks)
        self.info["splits"] = (
            {"train": f"0:{len(self._episode_stats)}"} if self._episode_stats else {}
        )
        if self._episode_stats:
            _write_json(self.root / STATS_PATH, stats_to_json(aggregate_stats(self._episode_stats)))
        _write_json(self.root / INFO_PATH, self.info)

    def finalize(self) -> None:
        """Replace the running stats (quantiles aggregated as an envelope over episodes, as
        LeRobot does) by exact stats over all frames. Idempotent; safe to skip."""
        if self._episode_stats:
            exact = compute_stats(LeRobotV3Dataset(self.root))
            _write_json(self.root / STATS_PATH, stats_to_json(exact))

    def __enter__(self) -> LeRobotV3Writer:
        return self

    def __exit__(self, exc_type, exc, traceback) -> None:
        self.clear_episode()
        if exc_type is None:
            self.finalize()
