"""From raw 0-255 sensor counts to the calibrated pad the policy sees.

value = clip(raw - baseline - noise_floor, 0, max_value), with

- baseline: the per-taxel median of the first `baseline_frames` frames (30, as 3D-ViTac's
  host code does); `rezero()` starts a new one (new mounting, a changed preload).
- drift tracking: piezoresistive films creep; while the pad is *not in contact*, the
  baseline follows the raw reading with an exponential moving average of rate
  `drift_rate` per frame. It freezes during contact so a held grasp is not absorbed.
- dead taxels: listed ones plus those stuck at `stuck_value` through the baseline (a short)
  read 0.

There is deliberately no per-frame max normalization: the contact gate thresholds absolute
counts, and normalizing each frame by its maximum would make noise look like a press.
The contact flag is `tacvla.contact_rule`'s rule with the real pad's values (`VITAC_PAD`)
unless configured otherwise; a policy trained on this pad's recordings gates with the same.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tacvla import keys
from tacvla.contact_rule import VITAC_PAD, ContactRule


@dataclass(frozen=True)
class CalibrationConfig:
    """Host-side calibration of one tactile pad."""

    baseline_frames: int = 30
    noise_floor: float = 3.0  # counts above the baseline still treated as noise
    max_value: float = 255.0
    drift_rate: float = 0.01  # EMA rate per frame while out of contact; 0 disables tracking
    dead_taxels: tuple[tuple[int, int], ...] = ()  # (row, col) pad taxels known to be broken
    stuck_value: int = 255  # taxels whose baseline median reaches this are marked dead
    contact_rule: ContactRule = VITAC_PAD
    pad_shape: tuple[int, int] = keys.TACTILE_SHAPE

    def __post_init__(self) -> None:
        if self.baseline_frames < 1:
            raise ValueError(f"baseline_frames: expected >= 1, got {self.baseline_frames}")
        if not 0.0 <= self.drift_rate <= 1.0:
            raise ValueError(f"drift_rate: expected in [0, 1], got {self.drift_rate}")
        rows, cols = self.pad_shape
        bad = [t for t in self.dead_taxels if not (0 <= t[0] < rows and 0 <= t[1] < cols)]
        if bad:
            raise ValueError(f"dead_taxels: {bad} outside the {self.pad_shape} pad")


@dataclass
class CalibratedFrame:
    """One calibrated pad reading."""

    raw: np.ndarray  # (rows, cols) uint8, as the device sent it (after remapping)
    values: np.ndarray  # (rows, cols) float32, calibrated counts: what `keys.TACTILE` holds
    contact: bool
    activity: int  # taxels above the contact threshold
    timestamp: float = 0.0


class TactileCalibrator:
    """Baseline, drift tracking, dead-taxel mask and contact flag for one pad."""

    def __init__(self, config: CalibrationConfig = CalibrationConfig()) -> None:
        self.config = config
        self.rezero()

    def rezero(self) -> None:
        """Start a new baseline from the next `baseline_frames` frames (touch nothing)."""
        self._collected: list[np.ndarray] = []
        self.baseline: np.ndarray | None = None  # (rows, cols) float32
        self.dead = np.zeros(self.config.pad_shape, dtype=bool)
        for row, col in self.config.dead_taxels:
            self.dead[row, col] = True

    @property
    def calibrated(self) -> bool:
        return self.baseline is not None

    def update(self, raw: np.ndarray, timestamp: float = 0.0) -> CalibratedFrame | None:
        """Feed one (rows, cols) raw frame. Returns None for the `baseline_frames` frames
        that make up the baseline, a calibrated frame afterwards."""
        if raw.shape != self.config.pad_shape:
            raise ValueError(
                f"raw tactile frame: expected {self.config.pad_shape}, got {raw.shape}"
            )
        if self.baseline is None:
            self._collected.append(raw.astype(np.float32))
            if len(self._collected) < self.config.baseline_frames:
                return None
            self.baseline = np.median(np.stack(self._collected), axis=0)  # (rows, cols)
            self.dead |= self.baseline >= self.config.stuck_value
            self._collected = []
            return None
        values = self.calibrate(raw)
        activity = int(self.config.contact_rule.activity(values))
        contact = activity > self.config.contact_rule.min_count
        if not contact and self.config.drift_rate > 0:
            self.baseline += self.config.drift_rate * (raw - self.baseline)
        return CalibratedFrame(raw, values, contact, activity, timestamp)

    def calibrate(self, raw: np.ndarray) -> np.ndarray:
        """(rows, cols) raw -> (rows, cols) float32 calibrated values (needs a baseline)."""
        if self.baseline is None:
            raise RuntimeError("no baseline yet: feed `baseline_frames` frames to update()")
        values = raw.astype(np.float32) - self.baseline - self.config.noise_floor
        values = np.clip(values, 0.0, self.config.max_value).astype(np.float32)
        values[self.dead] = 0.0
        return values
