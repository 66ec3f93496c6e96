import pytest

from tacvla.evaluate.wilson import wilson_interval


@pytest.mark.parametrize(
    ("k", "n", "expected"),
    [
        (14, 20, (0.481, 0.855)),
        (0, 20, (0.0, 0.161)),
        (20, 20, (0.839, 1.0)),
        (1, 2, (0.095, 0.905)),
    ],
)
def test_wilson_matches_published_values(k, n, expected):
    low, high = wilson_interval(k, n)
    assert low == pytest.approx(expected[0], abs=5e-4)
    assert high == pytest.approx(expected[1], abs=5e-4)


@pytest.mark.parametrize(("k", "n"), [(3, 0), (-1, 5), (6, 5)])
def test_wilson_rejects_impossible_counts(k, n):
    with pytest.raises(ValueError):
        wilson_interval(k, n)
