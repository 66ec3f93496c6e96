"""The one contact rule: its numpy and torch forms, its edge semantics, the pads' rules."""

import logging

import numpy as np
import pytest

from tacvla import keys
from tacvla.contact_rule import (
    PAD_RULES,
    SIM_PAD,
    VITAC_PAD,
    ContactRule,
    check_pad_rule,
    metadata_rule,
)


def test_more_than_min_count_taxels_strictly_above_threshold():
    rule = ContactRule(threshold=20.0, min_count=3)
    maps = np.zeros((4, *keys.TACTILE_SHAPE), np.float32)
    maps[0].flat[:3] = 25.0  # exactly min_count taxels: not contact
    maps[1].flat[:4] = 25.0  # one more: contact
    maps[2].flat[:10] = 20.0  # at the threshold is not above it
    maps[3].flat[:10] = 20.5
    assert rule.activity(maps).tolist() == [3, 4, 0, 10]
    assert rule.contact(maps).tolist() == [False, True, False, True]
    assert bool(rule.contact(maps[1])) and int(rule.activity(maps[1])) == 4  # one frame


def test_numpy_and_torch_forms_agree():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(0)
    maps = (rng.random((64, *keys.TACTILE_SHAPE)) < 0.05) * rng.integers(0, 12, (64, 15, 8))
    maps = maps.astype(np.float32)
    for rule in PAD_RULES.values():
        as_torch = rule.contact(torch.from_numpy(maps))
        assert as_torch.dtype == torch.bool
        assert as_torch.tolist() == rule.contact(maps).tolist()
        assert rule.activity(torch.from_numpy(maps)).tolist() == rule.activity(maps).tolist()
    assert SIM_PAD.contact(maps).any() and not SIM_PAD.contact(maps).all()


def test_pads_have_their_own_rules_and_values_are_validated():
    assert (SIM_PAD.threshold, SIM_PAD.min_count) == (5.0, 2)
    assert (VITAC_PAD.threshold, VITAC_PAD.min_count) == (20.0, 3)
    with pytest.raises(ValueError, match="min_count"):
        ContactRule(5.0, -1)
    assert ContactRule.from_dict({"threshold": 5, "min_count": 2.0}) == SIM_PAD
    with pytest.raises(ValueError, match="missing"):
        ContactRule.from_dict({"threshold": 5})


def test_a_policy_rule_other_than_the_pads_is_reported(caplog):
    assert metadata_rule({}) is None
    assert metadata_rule({"contact_rule": SIM_PAD.as_dict()}) == SIM_PAD
    with caplog.at_level(logging.WARNING):
        assert check_pad_rule(SIM_PAD, SIM_PAD, "here")
        assert check_pad_rule(None, SIM_PAD, "here")  # publishes no rule: nothing to compare
        assert not caplog.records
        assert not check_pad_rule(VITAC_PAD, SIM_PAD, "eval tight_shaft")
    assert "eval tight_shaft" in caplog.text and "above 20" in caplog.text
