import io
import re
import time

import numpy as np
import pytest

from tacvla import keys
from tacvla.hardware import cli
from tacvla.hardware.calibration import CalibrationConfig, TactileCalibrator
from tacvla.hardware.fake_device import FakeTactileDevice
from tacvla.hardware.monitor import _PALETTE, load_recording, render_pad, run_monitor
from tacvla.hardware.tactile_serial import TactileSerialReader

pytestmark = pytest.mark.timeout(30)


def test_render_pad_draws_every_taxel_on_an_absolute_scale():
    values = np.zeros((15, 8), np.float32)
    values[0, 0], values[1, 0] = 255.0, 127.5
    lines = render_pad(values).split("\n")
    assert len(lines) == 15
    colours = [list(map(int, re.findall(r"38;5;(\d+)m", line))) for line in lines]
    assert all(len(row) == 8 for row in colours)
    assert colours[0][0] == _PALETTE[-1] and colours[2][0] == _PALETTE[0]
    assert colours[1][0] == _PALETTE[len(_PALETTE) // 2]
    assert lines[0].count("██") == 8


def read_until_pressed(reader: TactileSerialReader, counts: int = 100, timeout_s: float = 5):
    """Frames sent before a press can still wait on the line (a loaded machine delays the
    reader): read until one shows the press."""
    deadline = time.monotonic() + timeout_s
    while reader.read().max() < counts:
        assert time.monotonic() < deadline, "no pressed frame reached the reader"


def test_monitor_records_calibrated_frames_with_contact(tmp_path):
    record = tmp_path / "pad.arrows"
    device = FakeTactileDevice(fps=200).start()
    try:
        with TactileSerialReader(device.path) as reader:
            calibrator = TactileCalibrator(CalibrationConfig(baseline_frames=10))
            device.press(0.0)
            out = io.StringIO()
            run_monitor(reader, calibrator, max_frames=5, record=record, out=out)
            device.press(150.0, (7, 4))
            read_until_pressed(reader)
            run_monitor(reader, calibrator, max_frames=5, record=tmp_path / "p2.arrows", out=out)
    finally:
        device.disappear()
    assert "\x1b[1;31mCONTACT" in out.getvalue()
    released, pressed = load_recording(record), load_recording(tmp_path / "p2.arrows")
    assert released[keys.TACTILE].shape == (5, 15, 8) and released["raw"].dtype == np.uint8
    assert not released["contact"].any() and pressed["contact"].all()
    assert pressed[keys.TACTILE].max() > 100  # absolute counts, not normalized to 1
    assert np.all(np.diff(pressed["timestamp"]) >= 0)


def test_cli_simulate_then_monitor(tmp_path, capsys):
    device = FakeTactileDevice(fps=200).start()
    try:
        record = tmp_path / "cli.arrows"
        args = ["--port", device.path, "--frames", "3", "--no-render", "--record", str(record)]
        cli.main(["monitor", *args, "--calibration.baseline-frames", "5"])
        assert load_recording(record)[keys.TACTILE].shape == (3, 15, 8)
    finally:
        device.disappear()
    cli.main(["simulate", "--duration", "0.2"])
    assert "fake tactile device on /dev/" in capsys.readouterr().out


def test_cli_monitor_applies_a_taxel_map_file(tmp_path):
    flipped = np.arange(120).reshape(15, 8)[::-1]  # the pad mounted upside down
    np.save(tmp_path / "map.npy", flipped)
    device = FakeTactileDevice(fps=200)
    device.baseline[:] = 20.0
    device.noise = 0.0
    device.baseline[0, :] = 90.0  # device row 0 is hot from the start...
    try:
        device.start()
        record = tmp_path / "mapped.arrows"
        args = ["--port", device.path, "--frames", "2", "--no-render", "--record", str(record)]
        args += ["--taxel-map", str(tmp_path / "map.npy"), "--calibration.baseline-frames", "2"]
        cli.main(["monitor", *args])
    finally:
        device.disappear()
    raw = load_recording(record)["raw"]
    assert (raw[:, 14, :] == 90).all() and (raw[:, :14, :] == 20).all()  # ...pad row 14


def test_cli_reports_a_missing_device():
    with pytest.raises(SystemExit, match="cannot open tactile device"):
        cli.main(["monitor", "--port", "/dev/nonexistent", "--frames", "1"])
