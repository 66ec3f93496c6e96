"""`tacvla tactile monitor --record` keeps a readable file through SIGTERM and SIGKILL (before
issue 11 it held every frame in memory and wrote nothing unless it exited cleanly)."""

from __future__ import annotations

import functools
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pyarrow as pa
import pytest

from tacvla import keys
from tacvla.hardware.calibration import CalibratedFrame
from tacvla.hardware.fake_device import FakeTactileDevice
from tacvla.hardware.monitor import TactileRecorder, load_recording

pytestmark = pytest.mark.timeout(60)


def _frame(t: float) -> CalibratedFrame:
    values = np.full((15, 8), t, np.float32)
    return CalibratedFrame(values.astype(np.uint8), values, False, 0, t)


def test_recorder_holds_at_most_one_chunk_in_memory(tmp_path):
    recorder = TactileRecorder(tmp_path / "pad.arrows", chunk_frames=10, chunk_seconds=1e9)
    for t in range(95):
        recorder.add(_frame(float(t)), None)
        assert len(recorder._pending) < 10
    assert recorder.frames_written == 90
    assert load_recording(tmp_path / "pad.arrows")[keys.TACTILE].shape == (90, 15, 8)
    recorder.close(np.ones((15, 8)))
    recording = load_recording(tmp_path / "pad.arrows")
    assert recording["timestamp"].tolist() == [float(t) for t in range(95)]
    assert (recording["baseline"] == 1).all()


def test_recorder_refuses_a_name_that_promises_npz(tmp_path):
    with pytest.raises(ValueError, match=r"\*\.arrows"):
        TactileRecorder(tmp_path / "pad.npz")


def test_torn_last_chunk_is_skipped(tmp_path):
    path = tmp_path / "pad.arrows"
    recorder = TactileRecorder(path, chunk_frames=5)
    for t in range(10):
        recorder.add(_frame(float(t)), None)
    recorder.close(None)
    path.write_bytes(path.read_bytes()[:-40])  # a kill in the middle of the second chunk
    assert load_recording(path)["timestamp"].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]


def test_recording_appears_only_with_its_first_chunk(tmp_path, monkeypatch):
    path = tmp_path / "pad.arrows"
    open_stream = pa.ipc.new_stream

    def new_stream(sink, schema):
        assert not path.exists(), "a reader could find the recording before its first chunk"
        return open_stream(sink, schema)

    monkeypatch.setattr(pa.ipc, "new_stream", new_stream)
    recorder = TactileRecorder(path, chunk_frames=3, chunk_seconds=1e9)
    recorder.add(_frame(0.0), None)
    assert not path.exists()
    for t in (1.0, 2.0):
        recorder.add(_frame(t), None)
    assert load_recording(path)["timestamp"].tolist() == [0.0, 1.0, 2.0]  # before close
    recorder.close(None)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pad.arrows"]


@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL])
def test_monitor_recording_is_readable_after_a_signal(tmp_path, stop):
    path = tmp_path / "pad.arrows"
    device = FakeTactileDevice(fps=200).start()
    command = [sys.executable, "-m", "tacvla.cli", "tactile", "monitor", "--port", device.path]
    command += ["--no-render", "--record", str(path), "--calibration.baseline-frames", "5"]
    # Started as a non-interactive shell starts a background job, SIGINT ignored: the
    # monitor must still stop on it (CI ran it so, and it hung until its timeout).
    ignore_sigint = functools.partial(signal.signal, signal.SIGINT, signal.SIG_IGN)
    process = subprocess.Popen(command, stderr=subprocess.PIPE, text=True, preexec_fn=ignore_sigint)
    try:
        deadline = time.monotonic() + 30
        while not (path.is_file() and len(load_recording(path)["timestamp"]) >= 150):
            assert process.poll() is None and time.monotonic() < deadline, process.stderr.read()
            time.sleep(0.2)
        os.kill(process.pid, stop)
        _, err = process.communicate(timeout=20)
    finally:
        if process.poll() is None:
            process.kill()
        device.disappear()
    recording = load_recording(path)
    frames = len(recording["timestamp"])
    assert frames >= 150 and np.all(np.diff(recording["timestamp"]) >= 0)
    if stop != signal.SIGKILL:  # a clean stop flushes the last partial chunk too
        assert process.returncode == 0 and f"recorded {frames} frames" in err
