"""Live terminal view of a tactile pad, and recording its frames.

The heatmap is drawn with ANSI 256-colour block characters (two per taxel, so the pad keeps
its aspect ratio), on an absolute scale 0..`max_value`: the same press looks the same in
every frame, as the contact gate sees it. Recordings are `.npz` files of time-aligned
per-frame arrays, ready to be written into a LeRobot dataset:

    observation.tactile  (N, rows, cols) float32   calibrated values (what the policy reads)
    raw                  (N, rows, cols) uint8     device counts after remapping
    contact              (N,) bool
    activity             (N,) int32                taxels above the contact threshold
    timestamp            (N,) float64              seconds since the recording started
    baseline             (rows, cols) float32      the baseline at the end
"""

from __future__ import annotations

import select
import sys
import time
from pathlib import Path
from typing import TextIO

import numpy as np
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


class TactileRecorder:
    """Accumulates calibrated frames and writes them as one `.npz` (see module docstring)."""

    def __init__(self) -> None:
        self.frames: list[CalibratedFrame] = []

    def add(self, frame: CalibratedFrame) -> None:
        self.frames.append(frame)

    def save(self, path: Path, baseline: np.ndarray | None) -> None:
        if not self.frames:
            raise ValueError(f"nothing recorded: not writing {path}")
        start = self.frames[0].timestamp
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(
            path,
            **{
                keys.TACTILE: np.stack([f.values for f in self.frames]),
                "raw": np.stack([f.raw for f in self.frames]),
                "contact": np.array([f.contact for f in self.frames], dtype=bool),
                "activity": np.array([f.activity for f in self.frames], dtype=np.int32),
                "timestamp": np.array([f.timestamp - start for f in self.frames]),
                "baseline": np.asarray(baseline, dtype=np.float32),
            },
        )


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
) -> TactileRecorder:
    """Read, calibrate, draw and optionally record until `max_frames` calibrated frames,
    `duration_s`, Ctrl-C or `q` + Enter; `z` + Enter re-zeroes the baseline.
    The recording is saved on every exit path."""
    recorder = TactileRecorder()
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
            if record is not None:
                recorder.add(frame)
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
        if record is not None and recorder.frames:
            recorder.save(record, calibrator.baseline)
            print(f"recorded {len(recorder.frames)} frames to {record}", file=sys.stderr)
    return recorder
