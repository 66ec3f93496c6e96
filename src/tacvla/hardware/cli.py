"""`tacvla tactile`: watch, record or simulate a serial tactile array.

tacvla tactile monitor --port /dev/ttyUSB0 [--baud 2000000] [--record out.arrows]
tacvla tactile simulate --pty        # prints a /dev/pts/N path to monitor
"""

from __future__ import annotations

import dataclasses
import signal
import sys
import time
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from tacvla.hardware.calibration import CalibrationConfig, TactileCalibrator
from tacvla.hardware.fake_device import FakeTactileDevice
from tacvla.hardware.monitor import run_monitor
from tacvla.hardware.tactile_serial import (
    DEFAULT_BAUD,
    LAYOUTS,
    PadLayout,
    TactileDeviceError,
    TactileSerialReader,
)


@dataclasses.dataclass(frozen=True)
class Monitor:
    """Show the live pad as a terminal heatmap with the contact flag; optionally record."""

    port: str
    """serial device, e.g. /dev/ttyUSB0"""
    baud: int = DEFAULT_BAUD
    layout: Literal["pad-15x8", "vitac-16x16"] = "pad-15x8"
    """device grid -> pad mapping (see tacvla.hardware.tactile_serial.LAYOUTS)"""
    taxel_map: Path | None = None
    """.npy of pad-shaped flat device indices (-1: unwired), overriding the layout's map"""
    record: Path | None = None
    """stream the calibrated frames to this .arrows file (read it with
    `tacvla.hardware.monitor.load_recording`; a kill loses at most the last second)"""
    frames: int | None = None
    """stop after this many calibrated frames"""
    duration: float | None = None
    """stop after this many seconds"""
    no_render: bool = False
    """do not draw (recording only)"""
    calibration: CalibrationConfig = dataclasses.field(default_factory=CalibrationConfig)


@dataclasses.dataclass(frozen=True)
class Simulate:
    """Run a fake tactile array on a pseudo-terminal (a press sweeps the pad every 3 s)."""

    pty: bool = True
    """serve on a pseudo-terminal (the only mode)"""
    fps: float = 100.0
    duration: float | None = None
    """stop after this many seconds (default: until Ctrl-C)"""
    rows: int = 15
    cols: int = 8


def _layout(args: Monitor) -> PadLayout:
    layout = LAYOUTS[args.layout]
    if args.taxel_map is None:
        return layout
    index = np.load(args.taxel_map)
    return dataclasses.replace(layout, taxel_map=tuple(map(tuple, index.tolist())))


def _stop_on_signal(signum: int, frame: object) -> None:
    raise KeyboardInterrupt  # run_monitor's way out: the recording is flushed and closed


def monitor(args: Monitor) -> None:
    calibrator = TactileCalibrator(args.calibration)
    # SIGINT too: a process started in the background by a non-interactive shell inherits
    # SIGINT ignored, and Python then installs no KeyboardInterrupt handler of its own.
    for stop in (signal.SIGTERM, signal.SIGINT):
        signal.signal(stop, _stop_on_signal)
    with TactileSerialReader(args.port, args.baud, _layout(args)) as reader:
        run_monitor(
            reader,
            calibrator,
            max_frames=args.frames,
            duration_s=args.duration,
            record=args.record,
            render=not args.no_render,
        )


def simulate(args: Simulate) -> None:
    if not args.pty:
        raise SystemExit("tacvla tactile simulate: only --pty is supported")
    device = FakeTactileDevice((args.rows, args.cols), fps=args.fps).start()
    print(f"fake tactile device on {device.path}", flush=True)
    print(f"  tacvla tactile monitor --port {device.path}", flush=True)
    start = time.monotonic()
    try:
        while args.duration is None or time.monotonic() - start < args.duration:
            phase = (time.monotonic() - start) % 3.0
            if phase < 1.0:  # press for one second, sweeping along the pad's long axis
                device.press(120.0, (phase * (args.rows - 1), (args.cols - 1) / 2))
            else:
                device.press(0.0)
            time.sleep(0.02)
    except KeyboardInterrupt:
        pass
    finally:
        device.disappear()
        print(f"wrote {device.frames_written} frames", file=sys.stderr)


def main(argv: list[str]) -> None:
    command = tyro.cli(
        Annotated[Monitor, tyro.conf.subcommand("monitor")]
        | Annotated[Simulate, tyro.conf.subcommand("simulate")],
        args=argv,
        prog="tacvla tactile",
    )
    try:
        if isinstance(command, Monitor):
            monitor(command)
        else:
            simulate(command)
    except TactileDeviceError as exc:
        raise SystemExit(f"tacvla tactile: {exc}") from None
