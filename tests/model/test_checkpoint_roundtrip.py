"""save_pretrained / load_pretrained reproduce the model exactly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tacvla.model import load_pretrained, save_pretrained


@pytest.mark.parametrize(
    ("config", "mode", "state_input"),
    [("tiny", "gated", "prompt"), ("tiny", "none", "prompt"), ("tiny-effnet", "gated", "token")],
)
def test_round_trip_reproduces_actions(tmp_path, make_model, make_batch, config, mode, state_input):
    model = make_model(
        config, tactile_mode=mode, state_input=state_input, **{"tactile.contact_threshold": 33.0}
    )
    save_pretrained(model, tmp_path / "ckpt")
    loaded = load_pretrained(tmp_path / "ckpt")
    assert loaded.config == model.config
    assert loaded.stats == model.stats
    batch = make_batch(model, 2, touching=True)
    noise = torch.randn(2, model.config.action_horizon, model.config.max_action_dim)
    expected = model.sample(model.make_observation(batch), noise=noise).actions
    actual = loaded.sample(loaded.make_observation(batch), noise=noise).actions
    assert torch.equal(actual, expected)


def test_numpy_statistics_are_saved_as_json(tmp_path):
    # Stats as `tacvla.data` computes them: numpy float32 arrays, not lists.
    from tacvla.model import build_policy_model
    from tacvla.model.fakes import fake_stats

    stats = {
        key: {name: np.asarray(values, np.float32) for name, values in entry.items()}
        for key, entry in fake_stats().items()
    }
    model = build_policy_model("tiny", stats)
    save_pretrained(model, tmp_path / "ckpt")
    assert load_pretrained(tmp_path / "ckpt").stats == model.stats


def test_load_refuses_a_foreign_checkpoint(tmp_path):
    from tacvla.checkpoint import save_checkpoint

    save_checkpoint(tmp_path / "other", {"w": torch.zeros(1)}, {"format": "something-else"})
    with pytest.raises(ValueError, match="expected a tacvla-policy-v1 checkpoint"):
        load_pretrained(tmp_path / "other")
