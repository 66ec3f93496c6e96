"""The driver against a fake device on a pseudo-terminal (no hardware needed)."""

import os
import time

import numpy as np
import pytest

from tacvla.hardware.fake_device import FakeTactileDevice
from tacvla.hardware.tactile_serial import LAYOUTS, TactileDeviceError, TactileSerialReader

pytestmark = pytest.mark.timeout(30)


def _known_frames(count):
    rng = np.random.default_rng(3)
    return [rng.integers(0, 256, (15, 8), dtype=np.uint8) for _ in range(count)]


def test_reads_the_frames_the_device_sends():
    with FakeTactileDevice() as device, TactileSerialReader(device.path) as reader:
        frames = _known_frames(3)
        for frame in frames:
            device.send_frame(frame)
        for frame in frames:
            np.testing.assert_array_equal(reader.read(latest=False), frame)


def test_latest_skips_stale_frames():
    with FakeTactileDevice() as device, TactileSerialReader(device.path) as reader:
        frames = _known_frames(4)
        for frame in frames:
            device.send_frame(frame)
        time.sleep(0.05)
        np.testing.assert_array_equal(reader.read(latest=True), frames[-1])


def test_garbage_and_short_rows_on_the_line_are_skipped():
    with FakeTactileDevice() as device, TactileSerialReader(device.path) as reader:
        good = _known_frames(2)
        device.write(b"\x00\xff\xfe\x13 boot v1.2\r\n\r\n")  # firmware banner + line noise
        device.send_frame(good[0])
        device.write(b"1 2 3\r\n" * 15 + b"\r\n")  # a frame of short rows
        device.send_frame(good[1])
        np.testing.assert_array_equal(reader.read(latest=False), good[0])
        np.testing.assert_array_equal(reader.read(latest=False), good[1])
        assert reader.parser.dropped == {"garbage": 1, "short row": 1}


def test_device_frames_are_remapped_to_the_pad():
    device = FakeTactileDevice(device_shape=(16, 16))
    with device, TactileSerialReader(device.path, layout=LAYOUTS["vitac-16x16"]) as reader:
        frame = np.random.default_rng(0).integers(0, 256, (16, 16), dtype=np.uint8)
        device.send_frame(frame)
        np.testing.assert_array_equal(reader.read(), frame[:15, :8])


def test_a_silent_device_times_out_with_a_hint():
    with FakeTactileDevice() as device, TactileSerialReader(device.path) as reader:
        device.write(b"12 13\r\n")
        with pytest.raises(TactileDeviceError, match=r"no complete \(15, 8\) frame.*baud"):
            reader.read(timeout_s=0.2)


def test_a_device_that_disappears_raises_after_the_reconnect_window():
    device = FakeTactileDevice().start()
    with TactileSerialReader(device.path, reconnect_timeout_s=0.3) as reader:
        reader.read()
        device.disappear()
        start = time.monotonic()
        with pytest.raises(TactileDeviceError, match=r"disappeared.*did not come back"):
            for _ in range(100):
                reader.read(timeout_s=0.5)
        assert time.monotonic() - start < 3.0


def test_a_device_that_comes_back_is_reconnected(tmp_path):
    # A udev-style stable name (a symlink) that points at whichever pty is current.
    link = tmp_path / "ttyTACTILE"
    first = FakeTactileDevice(seed=1).start()
    os.symlink(first.path, link)
    second = None
    try:
        with TactileSerialReader(str(link), reconnect_timeout_s=5.0) as reader:
            reader.read()
            first.disappear()
            second = FakeTactileDevice(seed=2).start()
            os.unlink(link)
            os.symlink(second.path, link)
            frame = reader.read(timeout_s=5.0)
            assert frame.shape == (15, 8) and reader.reconnects == 1
    finally:
        first.disappear()
        if second is not None:
            second.disappear()


def test_opening_a_missing_port_says_which():
    with pytest.raises(TactileDeviceError, match="cannot open tactile device /dev/nonexistent"):
        TactileSerialReader("/dev/nonexistent").open()
