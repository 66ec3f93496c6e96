import pytest
import torch

from tacvla.baselines.normalize import MinMaxNormalizer


def test_bounds_map_to_minus_one_and_one():
    norm = MinMaxNormalizer(torch.tensor([0.0, -2.0]), torch.tensor([10.0, 6.0]))
    x = torch.tensor([[0.0, -2.0], [10.0, 6.0], [5.0, 2.0]])
    expected = torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]])
    torch.testing.assert_close(norm(x), expected)
    torch.testing.assert_close(norm.unnormalize(norm(x)), x)


def test_constant_dimension_is_shifted_not_blown_up():
    norm = MinMaxNormalizer(torch.tensor([1.0, 3.0]), torch.tensor([2.0, 3.0]))
    x = torch.tensor([[1.5, 3.0], [1.5, 3.5]])
    out = norm(x)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out[:, 1], torch.tensor([0.0, 0.5]))
    # outputs on a constant dimension come back as the constant, whatever the model says
    torch.testing.assert_close(
        norm.unnormalize(torch.tensor([[0.0, 0.9]]))[0, 1], torch.tensor(3.0)
    )


def test_from_stats_reshapes_nested_lists_and_checks_sizes():
    stats = {"t": {"min": [[0.0] * 8] * 15, "max": [[100.0] * 8] * 15}}
    norm = MinMaxNormalizer.from_stats(stats, "t", (15, 8))
    assert norm.scale.shape == (15, 8)
    with pytest.raises(ValueError, match=r"'t'.*120 values, expected 7"):
        MinMaxNormalizer.from_stats(stats, "t", (7,))
    with pytest.raises(ValueError, match="lacks"):
        MinMaxNormalizer.from_stats({"t": {"min": [0.0]}}, "t", (1,))


def test_scalar_range_uses_the_extremes_or_the_default():
    stats = {"t": {"min": [0.0, 5.0], "max": [0.0, 200.0]}}  # the first taxel never pressed
    norm = MinMaxNormalizer.scalar_from_stats(stats, "t", default=(0.0, 255.0))
    torch.testing.assert_close(norm(torch.tensor([0.0, 200.0])), torch.tensor([-1.0, 1.0]))
    fallback = MinMaxNormalizer.scalar_from_stats({}, "t", default=(0.0, 255.0))
    torch.testing.assert_close(fallback(torch.tensor([255.0])), torch.tensor([1.0]))
