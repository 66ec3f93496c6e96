"""A simulated tactile array on a pseudo-terminal: what `tacvla tactile simulate --pty`
runs, and what the driver's tests read.

It speaks the frame format of `tactile_serial` (ASCII rows, blank-line delimiter) with a
realistic-looking signal: a per-taxel baseline of 15-40 counts, sensor noise, and a
Gaussian press of adjustable force and position. Like a real UART it drops bytes rather
than block when nobody reads. Tests can inject garbage, send short rows and make the
device disappear.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
import tty

import numpy as np

from tacvla import keys


class FakeTactileDevice:
    """A fake serial tactile pad; open `path` with `TactileSerialReader`.

    Args:
        device_shape: rows x cols the fake firmware scans.
        fps: frames per second written by `start()`.
        noise: standard deviation of the per-frame sensor noise, in counts.
        seed: for the baseline and noise.
    """

    def __init__(
        self,
        device_shape: tuple[int, int] = keys.TACTILE_SHAPE,
        fps: float = 100.0,
        noise: float = 1.0,
        seed: int = 0,
    ) -> None:
        self.rows, self.cols = device_shape
        self.fps, self.noise = fps, noise
        self._rng = np.random.default_rng(seed)
        self.baseline = self._rng.uniform(15, 40, device_shape)  # (rows, cols) counts
        self.press_force = 0.0  # counts added at the centre of the press
        self.press_center = (self.rows / 2, self.cols / 2)
        self.press_sigma = 1.2  # taxels
        self.frames_written = 0
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no CR/LF translation on the line
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def press(self, force: float, center: tuple[float, float] | None = None) -> None:
        """Press with peak `force` counts at (row, col) `center`; force 0 releases."""
        self.press_force = force
        if center is not None:
            self.press_center = center

    def frame(self) -> np.ndarray:
        """The current (rows, cols) uint8 reading."""
        rows, cols = np.mgrid[0 : self.rows, 0 : self.cols]
        distance2 = (rows - self.press_center[0]) ** 2 + (cols - self.press_center[1]) ** 2
        pressure = self.press_force * np.exp(-distance2 / (2 * self.press_sigma**2))
        reading = self.baseline + pressure + self._rng.normal(0, self.noise, self.baseline.shape)
        return np.clip(np.rint(reading), 0, 255).astype(np.uint8)

    @staticmethod
    def encode(frame: np.ndarray) -> bytes:
        """The wire form of one (rows, cols) frame."""
        lines = [" ".join(str(int(v)) for v in row) for row in frame]
        return ("\r\n".join(lines) + "\r\n\r\n").encode()

    def write(self, data: bytes) -> None:
        """Put bytes on the line; what does not fit in the pty buffer is lost, as on a UART."""
        with self._lock, contextlib.suppress(BlockingIOError, OSError):
            if self._master >= 0:
                os.write(self._master, data)

    def send_frame(self, frame: np.ndarray | None = None) -> None:
        self.write(self.encode(self.frame() if frame is None else frame))
        self.frames_written += 1

    def start(self) -> FakeTactileDevice:
        """Stream frames at `fps` from a background thread until `stop()`."""
        self._thread = threading.Thread(target=self._stream, name="fake-tactile", daemon=True)
        self._thread.start()
        return self

    def _stream(self) -> None:
        period = 1.0 / self.fps
        next_time = time.monotonic()
        while not self._stop.is_set():
            self.send_frame()
            next_time += period
            self._stop.wait(max(0.0, next_time - time.monotonic()))

    def stop(self) -> None:
        """Stop streaming; the port stays open."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)

    def disappear(self) -> None:
        """Unplug: close both ends of the pseudo-terminal, so reads fail and the path goes."""
        self.stop()
        with self._lock:
            for fd in (self._master, self._slave):
                if fd >= 0:  # closing twice could close an fd number reused by someone else
                    os.close(fd)
            self._master = self._slave = -1

    def __enter__(self) -> FakeTactileDevice:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.disappear()
