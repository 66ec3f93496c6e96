import json

import numpy as np
import pytest

from tacvla import keys
from tacvla.data.lerobot_v3 import LeRobotV3Dataset
from tacvla.data.stats import aggregate_stats, compute_stats, feature_stats

VECTOR = {"dtype": "float32", "shape": [2]}


def test_vector_stats_per_dimension_with_a_constant_dimension():
    values = np.stack([np.arange(101.0), np.full(101, 3.0)], axis=1)  # (101, 2)
    stats = feature_stats(values, VECTOR)
    np.testing.assert_allclose(stats["q01"], [1.0, 3.0])
    np.testing.assert_allclose(stats["q50"], [50.0, 3.0])
    np.testing.assert_allclose(stats["q99"], [99.0, 3.0])
    np.testing.assert_allclose(stats["min"], [0.0, 3.0])
    np.testing.assert_allclose(stats["max"], [100.0, 3.0])
    np.testing.assert_allclose(stats["std"], [np.sqrt((101**2 - 1) / 12), 0.0])
    assert stats["count"].tolist() == [101]
    assert all(np.isfinite(v).all() for v in stats.values())


def test_image_stats_are_per_channel_on_a_unit_scale():
    images = np.zeros((4, 8, 8, 3), np.uint8)
    images[..., 0], images[..., 1], images[..., 2] = 51, 255, 0
    images[2:, ..., 2] = 255
    stats = feature_stats(images, {"dtype": "video", "shape": [8, 8, 3]})
    assert stats["mean"].shape == (3, 1, 1)
    np.testing.assert_allclose(stats["mean"].ravel(), [0.2, 1.0, 0.5])
    np.testing.assert_allclose(stats["std"].ravel(), [0.0, 0.0, 0.5], atol=1e-12)


def test_aggregate_is_exact_for_moments_and_an_envelope_for_quantiles():
    rng = np.random.default_rng(0)
    parts = [rng.normal(i, 1 + i, size=(n, 2)) for i, n in enumerate([30, 50, 7])]
    per_part = [feature_stats(p, VECTOR) for p in parts]
    combined = aggregate_stats([{"x": stats} for stats in per_part])["x"]
    everything = np.concatenate(parts)
    np.testing.assert_allclose(combined["mean"], everything.mean(0))
    np.testing.assert_allclose(combined["std"], everything.std(0))
    np.testing.assert_allclose(combined["min"], everything.min(0))
    assert combined["count"].tolist() == [87]
    np.testing.assert_array_equal(combined["q01"], np.min([s["q01"] for s in per_part], 0))
    np.testing.assert_array_equal(combined["q99"], np.max([s["q99"] for s in per_part], 0))


def test_dataset_stats_match_the_frames(synthetic_dataset):
    dataset = LeRobotV3Dataset(synthetic_dataset)
    stats = compute_stats(dataset)
    actions = dataset.frames()[keys.ACTION]
    np.testing.assert_allclose(stats[keys.ACTION]["mean"], actions.mean(0), rtol=1e-6)
    np.testing.assert_allclose(stats[keys.ACTION]["q99"], np.quantile(actions, 0.99, axis=0))
    assert stats[keys.STATE]["q01"][2] == stats[keys.STATE]["q99"][2] == 7.0  # constant dim
    assert stats[keys.TACTILE]["mean"].shape == keys.TACTILE_SHAPE
    assert stats[keys.FRONT_IMAGE]["mean"].shape == (3, 1, 1)
    # The writer finalized the dataset with exactly these stats.
    written = json.loads((synthetic_dataset / "meta/stats.json").read_text())
    np.testing.assert_allclose(written[keys.ACTION]["q99"], stats[keys.ACTION]["q99"])


def test_empty_feature_is_an_error():
    with pytest.raises(ValueError, match="no frames"):
        feature_stats(np.zeros((0, 2)), VECTOR)
