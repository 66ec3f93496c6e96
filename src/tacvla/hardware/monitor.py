"""Live terminal view of a tactile pad, and recording its frames.

The heatmap is drawn with ANSI 256-colour block characters (two per taxel, so the pad keeps
its aspect ratio), on an absolute scale 0..`max_value`: the same press looks the same in
every frame, as the contact gate sees it.

Recordings stream to disk as an Arrow IPC stream (`.arrows`): one record batch per chunk of
`TactileRecorder.chunk_frames` frames (or `chunk_seconds`), written as it fills, so memory
stays bounded and a kill (even SIGKILL) loses at most the chunk being filled; a torn last
batch is skipped on reading. The file appears only once its first chunk is written, so a
reader never finds one without a chunk. `load_recording` returns time-aligned per-frame
arrays, ready to be written into a LeRobot dataset:

    observation.tactile  (N, rows, cols) float32   calibrated values (what the policy reads)
    raw                  (N, rows, cols) uint8     device counts after remapping
    contact              (N,) bool
    activity             (N,) int32                taxels above the contact threshold
    timestamp            (N,) float64              seconds since the recording started
    baseline             (rows, cols) float32      the baseline when the last chunk was written
"""

from __future__ import annotations

import json
import select
import sys
import time
from pathlib import Path
from typing import TextIO

import numpy as np
import pyarrow as pa
from tqdm import tqdm

from tacvla import keys
from tacvla.hardware.calibration import CalibratedFrame, TactileCalibrator
from tacvla.hardware.tactile_serial import TactileSerialReader

# dark blue -> cyan -> green -> yellow -> red: readable on dark and light terminals
# fmt: off
_PALETTE = (
    17, 18, 19, 20, 26, 32, 38, 44, 50, 49, 48, 47, 82, 118, 154, 190, 226, 220, 214, 208, 202,
    196, 160,
)
# fmt: on
_HOME, _CLEAR, _RESET = "\x1b[H", "\x1b[2J", "\x1b[0m"


def render_pad(values: np.ndarray, max_value: float = 255.0) -> str:
    """(rows, cols) calibrated values -> lines of coloured blocks, one row per pad row."""
    scaled = np.clip(values / max_value, 0.0, 1.0) * (len(_PALETTE) - 1)
    lines = []
    for row in np.rint(scaled).astype(int):
        cells = "".join(f"\x1b[38;5;{_PALETTE[level]}m██" for level in row)
        lines.append(cells + _RESET)
    return "\n".join(lines)


def render_status(frame: CalibratedFrame, fps: float, dropped: int) -> str:
    flag = "\x1b[1;31mCONTACT\x1b[0m" if frame.contact else "no contact"
    return (
        f"{flag}  activity {frame.activity:3d}  max {frame.values.max():5.1f}  "
        f"raw max {int(frame.raw.max()):3d}  {fps:5.1f} fps  dropped {dropped}"
    )


RECORDING_SUFFIX = ".arrows"


class TactileRecorder:
    """Streams calibrated frames to `path` in chunks (see the module docstring); use it as a
    context manager, or call `close`, which writes the last partial chunk."""

    def __init__(self, path: Path, chunk_frames: int = 256, chunk_seconds: float = 1.0) -> None:
        if path.suffix != RECORDING_SUFFIX:
            raise ValueError(
                f"recordings are Arrow IPC streams that survive a kill: name the file "
                f"*{RECORDING_SUFFIX}, got {path}"
            )
        self.path = path
        self.chunk_frames, self.chunk_seconds = chunk_frames, chunk_seconds
        self.frames_written = 0
        self._pending: list[CalibratedFrame] = []
        self._start: float | None = None
        self._flushed_at = time.monotonic()
        self._sink: pa.OSFile | None = None
        self._writer: pa.ipc.RecordBatchStreamWriter | None = None

    def add(self, frame: CalibratedFrame, baseline: np.ndarray | None) -> None:
        """Queue `frame`; writes a chunk once `chunk_frames` or `chunk_seconds` are reached."""
        if self._start is None:
            self._start = frame.timestamp
        self._pending.append(frame)
        full = len(self._pending) >= self.chunk_frames
        if full or time.monotonic() - self._flushed_at >= self.chunk_seconds:
            self.flush(baseline)

    def flush(self, baseline: np.ndarray | None) -> None:
        """Write the queued frames as one record batch (nothing if none are queued)."""
        self._flushed_at = time.monotonic()
        if not self._pending:
            return
        frames, self._pending = self._pending, []
        assert self._start is not None
        rows, cols = frames[0].values.shape
        batch = pa.record_batch(
            {
                keys.TACTILE: _fixed_lists([f.values for f in frames], np.float32),
                "raw": _fixed_lists([f.raw for f in frames], np.uint8),
                "contact": pa.array([f.contact for f in frames], pa.bool_()),
                "activity": pa.array([f.activity for f in frames], pa.int32()),
                "timestamp": pa.array([f.timestamp - self._start for f in frames], pa.float64()),
            }
        )
        first = self._writer is None
        if first:
            # the stream is opened under a temporary name and renamed once its first chunk
            # is on disk, so a file at `path` always holds at least one complete chunk
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._sink = pa.OSFile(str(self._partial_path), "wb")
            schema = batch.schema.with_metadata({"shape": json.dumps([rows, cols])})
            self._writer = pa.ipc.new_stream(self._sink, schema)
        assert self._writer is not None and self._sink is not None
        shown = np.zeros((rows, cols)) if baseline is None else np.asarray(baseline)
        metadata = {"baseline": json.dumps(shown.astype(float).tolist())}
        self._writer.write_batch(batch.replace_schema_metadata(None), custom_metadata=metadata)
        self._sink.flush()
        if first:
            self._partial_path.replace(self.path)  # the open file keeps being written
        self.frames_written += len(frames)

    @property
    def _partial_path(self) -> Path:
        return self.path.with_name(self.path.name + ".partial")

    def close(self, baseline: np.ndarray | None) -> None:
        """Write what is queued and close the stream (safe to call twice)."""
        self.flush(baseline)
        if self._writer is not None and self._sink is not None:
            self._writer.close()
            self._sink.close()
            self._writer = self._sink = None


def load_recording(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of a recording (see the module docstring); a chunk torn by a kill is
    skipped, so every complete chunk before it is returned."""
    with pa.OSFile(str(path), "rb") as source:
        try:
            reader = pa.ipc.open_stream(source)
        except pa.ArrowInvalid as exc:
            raise ValueError(f"{path}: no complete chunk was written ({exc})") from exc
        rows, cols = json.loads(reader.schema.metadata[b"shape"])
        batches, baseline = [], np.zeros((rows, cols), np.float32)
        while True:
            try:
                batch, metadata = reader.read_next_batch_with_custom_metadata()
            except (StopIteration, pa.ArrowInvalid, OSError):  # the end, or a torn chunk
                break
            batches.append(batch)
            baseline = np.asarray(json.loads(metadata[b"baseline"]), np.float32)
    table = pa.Table.from_batches(batches, reader.schema)
    count = table.num_rows

    def grid(name: str, dtype: type) -> np.ndarray:
        flat = table[name].combine_chunks().flatten().to_numpy(zero_copy_only=False)
        return flat.astype(dtype).reshape(count, rows, cols)

    return {
        keys.TACTILE: grid(keys.TACTILE, np.float32),
        "raw": grid("raw", np.uint8),
        "contact": table["contact"].to_numpy(zero_copy_only=False).astype(bool),
        "activity": table["activity"].to_numpy().astype(np.int32),
        "timestamp": table["timestamp"].to_numpy(),
        "baseline": baseline,
    }


def _fixed_lists(grids: list[np.ndarray], dtype: type) -> pa.FixedSizeListArray:
    flat = np.stack(grids).astype(dtype)  # (N, rows, cols)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)), flat[0].size)


def _typed_command(stream: TextIO) -> str | None:
    """A line typed on an interactive stdin, without blocking."""
    if not stream.isatty() or not select.select([stream], [], [], 0)[0]:
        return None
    return stream.readline().strip().lower()


def run_monitor(
    reader: TactileSerialReader,
    calibrator: TactileCalibrator,
    *,
    max_frames: int | None = None,
    duration_s: float | None = None,
    record: Path | None = None,
    render: bool = True,
    out: TextIO = sys.stdout,
    commands: TextIO = sys.stdin,
) -> int:
    """Read, calibrate, draw and optionally record until `max_frames` calibrated frames,
    `duration_s`, Ctrl-C or `q` + Enter; `z` + Enter re-zeroes the baseline. Returns the
    number of calibrated frames. The recording streams to `record` (`TactileRecorder`) and
    is closed on every exit path."""
    recorder = None if record is None else TactileRecorder(record)
    deadline = None if duration_s is None else time.monotonic() + duration_s
    progress: tqdm | None = tqdm(total=calibrator.config.baseline_frames, desc="baseline")
    calibrated_frames, last, fps, redraw_at = 0, time.monotonic(), 0.0, 0.0
    if render:
        out.write(_CLEAR)
    try:
        while max_frames is None or calibrated_frames < max_frames:
            if deadline is not None and time.monotonic() > deadline:
                break
            command = _typed_command(commands)
            if command == "q":
                break
            if command == "z":
                calibrator.rezero()
                if progress is not None:
                    progress.close()
                progress = tqdm(total=calibrator.config.baseline_frames, desc="re-zero")
            frame = calibrator.update(reader.read(), timestamp=time.time())
            if frame is None:
                if progress is not None:
                    progress.update(1)
                continue
            if progress is not None:
                progress.close()
                progress = None
            calibrated_frames += 1
            now = time.monotonic()
            fps = 0.9 * fps + 0.1 / max(now - last, 1e-6)
            last = now
            if recorder is not None:
                recorder.add(frame, calibrator.baseline)
            if render and now >= redraw_at:  # a terminal cannot draw at the device's rate
                redraw_at = now + 1 / 30
                dropped = sum(reader.parser.dropped.values())
                out.write(f"{_HOME}{render_pad(frame.values, calibrator.config.max_value)}\n")
                out.write(render_status(frame, fps, dropped) + "\x1b[K\n")
                out.write("z + Enter: re-zero   q + Enter: quit\n")
                out.flush()
    except KeyboardInterrupt:
        pass
    finally:
        if progress is not None:
            progress.close()
        if recorder is not None:
            recorder.close(calibrator.baseline)
            print(f"recorded {recorder.frames_written} frames to {record}", file=sys.stderr)
    return calibrated_frames
