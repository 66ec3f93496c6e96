"""Serial driver for 3D-ViTac-style piezoresistive tactile arrays (pyserial).

Frame format assumed (that of 3D-ViTac's Arduino firmware and its host reader): the
microcontroller scans the pad through multiplexers, reduces each 10-bit ADC sample to 8
bits, and prints one ASCII line per device row, `rows` lines of `cols` whitespace-separated
integers 0-255, then one blank line ending the frame, at 2,000,000 baud:

    12 10 11 ... 9\\r\\n      <- device row 0, `cols` values
    ...
    11 13 10 ... 12\\r\\n     <- device row `rows - 1`
    \\r\\n                    <- frame delimiter

The parser keeps only well-formed frames and counts the others by reason: garbage bytes or
tokens, values above 255, short or long rows, too few or too many rows (a frame we joined in
the middle is one of those), lines longer than any valid row. `PadLayout` then maps the
device grid onto the pad (15 x 8 by default) with an optional taxel remapping.

Known limit: the format has no frame counter or checksum, so bytes lost from row k of one
frame to row k of a later one (the blank line between them included) yield one frame of the
right size, spliced from two instants; it is accepted and not counted. The next frame is
whole again. No discontinuity test tells such frames from real ones on the simulated pad:
`benchmarks/tactile_splice.py` (results/bench/tactile_splice.json) measured a row-to-row
step test and a step-not-in-either-neighbour test; at thresholds with at most 0.1% false
alarms on every recorded source (10 fps datasets and the pad read at 100 Hz), each flags
under 1% of the splices that change a taxel by more than 20 counts, because contacts make
and break straight, row-wide edges from one frame to the next. Rerun it with
`--recordings` on a real pad's recordings before counting anything; firmware that numbered
its frames would end this.

A device that disappears (unplugged, `EIO` on the port): the reader closes the port and tries
to reopen the same path for `reconnect_timeout_s`; if it comes back the partial frame is
dropped and reading continues, otherwise `TactileDeviceError` says what happened.
"""

from __future__ import annotations

import collections
import logging
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np

from tacvla import keys

log = logging.getLogger(__name__)

DEFAULT_BAUD = 2_000_000


class TactileDeviceError(RuntimeError):
    """The tactile device is gone, silent, or sends nothing we can parse."""


@dataclass(frozen=True)
class PadLayout:
    """How the device's scan grid maps onto the pad the model sees.

    `taxel_map[r][c]` is the flat (row-major) device index feeding pad taxel (r, c), or -1
    for a pad taxel with no wire (it reads 0 and should be listed as dead). Without a map
    the pad is the top-left `pad_shape` corner of the device grid (identity when equal).
    """

    device_shape: tuple[int, int] = keys.TACTILE_SHAPE
    pad_shape: tuple[int, int] = keys.TACTILE_SHAPE
    taxel_map: tuple[tuple[int, ...], ...] | None = None

    def __post_init__(self) -> None:
        (device_rows, device_cols), (pad_rows, pad_cols) = self.device_shape, self.pad_shape
        if self.taxel_map is None:
            if pad_rows > device_rows or pad_cols > device_cols:
                raise ValueError(
                    f"pad_shape {self.pad_shape} does not fit device_shape {self.device_shape}; "
                    "give a taxel_map"
                )
            return
        index = np.asarray(self.taxel_map)
        if index.shape != self.pad_shape:
            raise ValueError(f"taxel_map: expected shape {self.pad_shape}, got {index.shape}")
        if index.min() < -1 or index.max() >= device_rows * device_cols:
            raise ValueError(
                f"taxel_map: expected indices in [-1, {device_rows * device_cols}), got "
                f"[{index.min()}, {index.max()}]"
            )

    def remap(self, device_frame: np.ndarray) -> np.ndarray:
        """(device_rows, device_cols) uint8 -> (pad_rows, pad_cols) uint8."""
        if self.taxel_map is None:
            pad_rows, pad_cols = self.pad_shape
            return device_frame[:pad_rows, :pad_cols].copy()
        index = np.asarray(self.taxel_map)  # (pad_rows, pad_cols) flat device indices
        pad = device_frame.reshape(-1)[np.maximum(index, 0)]
        pad[index < 0] = 0
        return pad


LAYOUTS: dict[str, PadLayout] = {
    # firmware that sends exactly the pad (TacVLA's 15 x 8 finger pad)
    "pad-15x8": PadLayout(),
    # 3D-ViTac's stock 16 x 16 scan; the 15 x 8 pad wired to its top-left corner
    "vitac-16x16": PadLayout(device_shape=(16, 16)),
}


class FrameParser:
    """Turns a byte stream into (rows, cols) uint8 device frames; see the module docstring.

    `frames` counts good frames, `dropped` counts bad ones by reason.
    """

    def __init__(self, device_shape: tuple[int, int], max_line_bytes: int | None = None) -> None:
        self.rows, self.cols = device_shape
        # a valid row is at most cols * "255 " plus CR LF
        self.max_line_bytes = max_line_bytes or 4 * self.cols + 8
        self.frames = 0
        self.dropped: Counter[str] = Counter()
        self._buffer = bytearray()
        self._reset_frame()

    def _reset_frame(self) -> None:
        self._rows: list[list[int]] = []
        self._problem: str | None = None

    def reset(self) -> None:
        """Forget the partial line and frame (after a reconnect)."""
        self._buffer.clear()
        self._reset_frame()

    def feed(self, data: bytes) -> list[np.ndarray]:
        """Parse `data`; returns the frames it completed, oldest first."""
        self._buffer += data
        frames = []
        *lines, rest = self._buffer.split(b"\n")
        self._buffer = bytearray(rest)
        for line in lines:
            frame = self._line(bytes(line))
            if frame is not None:
                frames.append(frame)
        # The partial line comes after every complete one: it can spoil only the frame it
        # starts or continues, never one the complete lines just finished.
        if len(self._buffer) > self.max_line_bytes:  # a flood without newlines
            self._buffer.clear()
            self._problem = self._problem or "overlong line"
        return frames

    def _line(self, line: bytes) -> np.ndarray | None:
        line = line.strip()
        if not line:  # the frame delimiter
            frame = self._finish()
            self._reset_frame()
            return frame
        if self._problem is not None:
            return None
        if len(line) > self.max_line_bytes:
            self._problem = "overlong line"
        elif len(self._rows) == self.rows:
            self._problem = "too many rows"
        else:
            tokens = line.split()
            if not all(token.isdigit() for token in tokens):
                self._problem = "garbage"
            elif len(tokens) != self.cols:
                self._problem = "short row" if len(tokens) < self.cols else "long row"
            else:
                values = [int(token) for token in tokens]
                if max(values) > 255:
                    self._problem = "value above 255"
                else:
                    self._rows.append(values)
        return None

    def _finish(self) -> np.ndarray | None:
        if self._problem is None and not self._rows:
            return None  # repeated blank lines
        problem = self._problem or (None if len(self._rows) == self.rows else "too few rows")
        if problem is not None:
            self.dropped[problem] += 1
            return None
        self.frames += 1
        return np.asarray(self._rows, dtype=np.uint8)


class TactileSerialReader:
    """Reads pad frames from a serial tactile array.

    Args:
        port: device path (`/dev/ttyUSB0`, or a pseudo-terminal from `tacvla tactile simulate`).
        baud: line speed; 3D-ViTac firmware uses 2,000,000.
        layout: device grid -> pad mapping.
        reconnect_timeout_s: how long to wait for a vanished device to come back.

    Use as a context manager; `read()` returns the newest complete (pad_rows, pad_cols)
    uint8 frame.
    """

    def __init__(
        self,
        port: str,
        baud: int = DEFAULT_BAUD,
        layout: PadLayout = LAYOUTS["pad-15x8"],
        reconnect_timeout_s: float = 2.0,
    ) -> None:
        self.port, self.baud, self.layout = port, baud, layout
        self.reconnect_timeout_s = reconnect_timeout_s
        self.parser = FrameParser(layout.device_shape)
        self.reconnects = 0
        self._serial: Any = None
        self._pending: collections.deque[np.ndarray] = collections.deque(maxlen=64)

    def open(self) -> TactileSerialReader:
        import serial  # pyserial: the `serve` extra

        try:
            self._serial = serial.Serial(self.port, self.baud, timeout=0.05)
        except (serial.SerialException, OSError) as exc:
            raise TactileDeviceError(f"cannot open tactile device {self.port}: {exc}") from exc
        return self

    def close(self) -> None:
        if self._serial is not None:
            self._serial.close()
            self._serial = None

    def __enter__(self) -> TactileSerialReader:
        return self.open()

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def read(self, timeout_s: float = 1.0, latest: bool = True) -> np.ndarray:
        """The next pad frame (the newest one if `latest`, skipping stale ones), as
        (pad_rows, pad_cols) uint8. Raises `TactileDeviceError` if none arrives in time."""
        if self._serial is None:
            raise TactileDeviceError(f"tactile device {self.port} is not open")
        deadline = time.monotonic() + timeout_s
        received = 0
        while True:
            chunk = self._read_bytes()
            received += len(chunk)
            self._pending.extend(self.parser.feed(chunk))
            if self._pending:
                frame = self._pending.pop() if latest else self._pending.popleft()
                if latest:
                    self._pending.clear()
                return self.layout.remap(frame)
            if time.monotonic() > deadline:
                raise TactileDeviceError(
                    f"no complete {self.layout.device_shape} frame from {self.port} in "
                    f"{timeout_s} s ({received} bytes received, dropped frames: "
                    f"{dict(self.parser.dropped)}); check the baud rate and the frame format"
                )

    def _read_bytes(self) -> bytes:
        import serial

        try:
            return self._serial.read(max(1, self._serial.in_waiting))
        except (serial.SerialException, OSError) as exc:
            log.warning("tactile device %s lost (%s); reconnecting", self.port, exc)
            self._reconnect(exc)
            return b""

    def _reconnect(self, cause: Exception) -> None:
        self.close()
        self.parser.reset()
        self._pending.clear()
        deadline = time.monotonic() + self.reconnect_timeout_s
        while time.monotonic() < deadline:
            try:
                self.open()
            except TactileDeviceError:
                time.sleep(0.1)
                continue
            self.reconnects += 1
            log.warning("tactile device %s is back", self.port)
            return
        raise TactileDeviceError(
            f"tactile device {self.port} disappeared ({cause}) and did not come back within "
            f"{self.reconnect_timeout_s} s"
        ) from cause
