"""Contact detector, debouncer, tactile encoder and normalization."""

from __future__ import annotations

import pytest
import torch

from tacvla import keys
from tacvla.contact_rule import ContactRule
from tacvla.model.fakes import fake_stats
from tacvla.model.normalize import Normalizer
from tacvla.model.tactile import ContactDebouncer, ContactDetector, TactileEncoder, sincos_2d


def test_contact_needs_more_than_min_count_taxels_above_threshold():
    detector = ContactDetector(ContactRule(threshold=20.0, min_count=3))
    maps = torch.zeros(3, *keys.TACTILE_SHAPE)
    maps[0].view(-1)[:3] = 25.0  # exactly min_count taxels: not contact
    maps[1].view(-1)[:4] = 25.0  # one more: contact
    maps[2].view(-1)[:10] = 20.0  # at the threshold is not above it
    contact, activity = detector(maps)
    assert contact.tolist() == [False, True, False]
    assert activity.tolist() == [3.0, 4.0, 0.0]


def test_debouncer_holds_the_flag():
    passthrough = ContactDebouncer()
    assert [passthrough.update(c) for c in (True, False, True)] == [True, False, True]
    held = ContactDebouncer(on_frames=2, off_frames=3)
    frames = [True, False, True, True, False, False, True, False, False, False]
    assert [held.update(c) for c in frames] == [
        False, False, False, True, True, True, True, True, True, False,
    ]  # fmt: skip
    held.reset()
    assert held.update(True) is False


def test_tactile_encoder_shape_and_fixed_positions():
    encoder = TactileEncoder(width=32, hidden_dim=16, token_dim=8)
    tokens = encoder(torch.randn(4, *keys.TACTILE_SHAPE))
    assert tokens.shape == (4, 36, 32)
    assert "pos_embedding" not in encoder.state_dict()  # fixed, rebuilt from the config
    pos = sincos_2d(6, 6, 32)
    assert pos.shape == (36, 32)
    assert torch.unique(pos, dim=0).shape[0] == 36  # every grid cell is distinguishable
    # Row neighbours share the column half of the embedding exactly.
    assert torch.equal(pos[0, 16:], pos[6, 16:]) and not torch.equal(pos[0, :16], pos[6, :16])


def test_quantile_normalization_maps_q01_q99_to_unit_range():
    stats = fake_stats(state_dim=3)
    stats[keys.STATE]["q01"] = [0.0, -2.0, 5.0]
    stats[keys.STATE]["q99"] = [1.0, 2.0, 5.0]  # the last dimension is constant
    norm = Normalizer(keys.STATE, stats, "quantile")
    low = norm.normalize(torch.tensor([0.0, -2.0, 5.0]))
    high = norm.normalize(torch.tensor([1.0, 2.0, 5.0]))
    torch.testing.assert_close(low[:2], torch.tensor([-1.0, -1.0]), atol=1e-5, rtol=0)
    torch.testing.assert_close(high[:2], torch.tensor([1.0, 1.0]), atol=1e-5, rtol=0)
    # A constant dimension has a floored range, so a small deviation stays small.
    assert abs(norm.normalize(torch.tensor([0.0, 0.0, 5.01]))[2]) < 3
    x = torch.randn(5, 3)
    torch.testing.assert_close(norm.unnormalize(norm.normalize(x)), x)


def test_zscore_and_reduced_tactile_normalization():
    stats = fake_stats(state_dim=2)
    stats[keys.STATE]["mean"], stats[keys.STATE]["std"] = [1.0, -1.0], [2.0, 0.5]
    norm = Normalizer(keys.STATE, stats, "zscore")
    torch.testing.assert_close(norm.normalize(torch.tensor([3.0, -1.0])), torch.tensor([1.0, 0.0]))
    tactile = Normalizer(keys.TACTILE, stats, "quantile", reduce=True)
    assert tactile.offset.ndim == 0
    torch.testing.assert_close(tactile.normalize(torch.tensor(255.0)), torch.tensor(1.0))


def test_missing_stats_are_named():
    with pytest.raises(ValueError, match=r"missing key 'observation\.state'"):
        Normalizer(keys.STATE, {}, "quantile")
    with pytest.raises(ValueError, match=r"missing \['q01', 'q99'\]"):
        Normalizer(keys.STATE, {keys.STATE: {"mean": [0.0]}}, "quantile")
