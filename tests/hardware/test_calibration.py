import numpy as np
import pytest

from tacvla.contact_rule import VITAC_PAD, ContactRule
from tacvla.hardware.calibration import CalibrationConfig, TactileCalibrator

SHAPE = (15, 8)


def _calibrated(config: CalibrationConfig, level: float = 30.0) -> TactileCalibrator:
    calibrator = TactileCalibrator(config)
    for _ in range(config.baseline_frames):
        assert calibrator.update(np.full(SHAPE, level, np.uint8)) is None
    assert calibrator.calibrated
    return calibrator


def test_baseline_is_the_median_of_the_first_frames():
    rng = np.random.default_rng(0)
    frames = rng.integers(20, 40, (5, *SHAPE)).astype(np.uint8)
    frames[2] = 250  # one glitched frame must not shift a median baseline
    calibrator = TactileCalibrator(CalibrationConfig(baseline_frames=5))
    assert [calibrator.update(frame) for frame in frames] == [None] * 5
    np.testing.assert_allclose(calibrator.baseline, np.median(frames, axis=0))
    assert calibrator.update(frames[0]) is not None


def test_values_are_clipped_absolute_counts_above_baseline_and_noise_floor():
    config = CalibrationConfig(baseline_frames=3, noise_floor=3.0, max_value=100.0)
    calibrator = _calibrated(config, level=30.0)
    raw = np.full(SHAPE, 30, np.uint8)
    raw[0, 0], raw[0, 1], raw[0, 2], raw[0, 3] = 32, 43, 83, 250
    values = calibrator.calibrate(raw)
    assert values.dtype == np.float32
    assert values[0, :4].tolist() == [0.0, 10.0, 50.0, 100.0]
    assert values[1:].max() == 0.0  # no per-frame normalization: a quiet pad stays 0


def test_contact_flag_uses_threshold_and_count():
    config = CalibrationConfig(baseline_frames=1, noise_floor=0, contact_rule=ContactRule(20, 3))
    calibrator = _calibrated(config, level=10.0)
    raw = np.full(SHAPE, 10, np.uint8)
    raw[0, :3] = 40  # three taxels above threshold: not more than min_count
    frame = calibrator.update(raw)
    assert frame is not None and (frame.activity, frame.contact) == (3, False)
    raw[0, 3] = 40
    frame = calibrator.update(raw)
    assert frame is not None and (frame.activity, frame.contact) == (4, True)


def test_real_pad_rule_is_the_default_and_the_model_detector_agrees():
    torch = pytest.importorskip("torch")
    tactile = pytest.importorskip("tacvla.model.tactile")
    config = CalibrationConfig(baseline_frames=1, noise_floor=0.0, drift_rate=0.0)
    assert config.contact_rule == VITAC_PAD
    detector = tactile.ContactDetector(config.contact_rule)  # the torch form of the rule
    calibrator = _calibrated(config, level=0.0)
    rng = np.random.default_rng(1)
    for _ in range(50):
        raw = (rng.random(SHAPE) < rng.random() * 0.1) * rng.integers(0, 60, SHAPE)
        frame = calibrator.update(raw.astype(np.uint8))
        contact, activity = detector(torch.from_numpy(frame.values)[None])
        assert (frame.contact, frame.activity) == (bool(contact[0]), int(activity[0]))


def test_drift_is_tracked_only_out_of_contact():
    config = CalibrationConfig(baseline_frames=1, noise_floor=3.0, drift_rate=0.05)
    calibrator = _calibrated(config, level=30.0)
    for _ in range(300):  # the film creeps up by 10 counts: out of contact, tracked away
        frame = calibrator.update(np.full(SHAPE, 40, np.uint8))
    assert frame.values.max() == 0.0
    np.testing.assert_allclose(calibrator.baseline, 40.0, atol=0.1)

    pressed = np.full(SHAPE, 40, np.uint8)
    pressed[4:8, 2:6] = 140  # a held grasp must not be absorbed into the baseline
    for _ in range(300):
        frame = calibrator.update(pressed)
    assert frame.contact and frame.values[5, 3] == pytest.approx(97.0, abs=0.2)

    untracked = _calibrated(CalibrationConfig(baseline_frames=1, drift_rate=0.0), level=30.0)
    for _ in range(10):
        frame = untracked.update(np.full(SHAPE, 40, np.uint8))
    assert frame.values.max() == 7.0


def test_dead_taxels_listed_or_stuck_read_zero():
    config = CalibrationConfig(baseline_frames=2, dead_taxels=((0, 0),))
    calibrator = TactileCalibrator(config)
    raw = np.full(SHAPE, 30, np.uint8)
    raw[3, 3] = 255  # shorted taxel
    calibrator.update(raw)
    calibrator.update(raw)
    pressed = raw.copy()
    pressed[0, 0], pressed[0, 1] = 200, 200
    values = calibrator.calibrate(pressed)
    assert values[0, 0] == 0.0 and values[3, 3] == 0.0 and values[0, 1] > 100


def test_rezero_takes_a_new_baseline():
    config = CalibrationConfig(baseline_frames=2, drift_rate=0.0)
    calibrator = _calibrated(config, level=30.0)
    calibrator.rezero()
    assert not calibrator.calibrated
    for _ in range(2):
        calibrator.update(np.full(SHAPE, 60, np.uint8))
    assert calibrator.calibrate(np.full(SHAPE, 60, np.uint8)).max() == 0.0


def test_bad_input_is_rejected_with_the_expected_shape():
    with pytest.raises(ValueError, match=r"expected \(15, 8\), got \(8, 15\)"):
        TactileCalibrator().update(np.zeros((8, 15), np.uint8))
    with pytest.raises(ValueError, match="dead_taxels"):
        CalibrationConfig(dead_taxels=((15, 0),))
    with pytest.raises(RuntimeError, match="no baseline"):
        TactileCalibrator().calibrate(np.zeros(SHAPE, np.uint8))
