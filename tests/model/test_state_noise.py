"""Training-only noise on the proprioceptive state (`state_noise_std`): it reaches the
training loss through the state's real dims only, and never changes inference."""

from __future__ import annotations

import pytest
import torch

from tacvla.model.configs import get_config


def _fixed_noise_and_time(model):
    generator = torch.Generator().manual_seed(1)
    shape = (2, model.config.action_horizon, model.config.max_action_dim)
    return torch.randn(shape, generator=generator), torch.tensor([0.3, 0.8])


def _pair(make_model, std=0.5, state_input="token"):
    """The same weights without and with state noise."""
    plain = make_model(state_input=state_input)
    noised = make_model(state_input=state_input, state_noise_std=std)
    noised.load_state_dict(plain.state_dict())
    return plain, noised


def test_noise_moves_only_the_states_real_dims(make_model, make_batch):
    _, noised = _pair(make_model, std=0.5)
    observation = noised.make_observation(make_batch(noised))
    torch.manual_seed(0)
    moved = noised._noised_state(observation).state - observation.state
    real, padded = moved[:, : noised.state_dim], moved[:, noised.state_dim :]
    assert padded.shape[1] > 0 and torch.equal(padded, torch.zeros_like(padded))
    assert (real != 0).all()
    assert 0.3 < float(real.std()) < 0.7  # drawn at the configured scale


@pytest.mark.parametrize("state_input", ["token", "expert"])
def test_noise_changes_the_training_loss(make_model, make_batch, state_input):
    plain, noised = _pair(make_model, std=0.5, state_input=state_input)
    batch = make_batch(plain)
    noise, time = _fixed_noise_and_time(plain)
    torch.manual_seed(0)
    clean = plain.compute_loss(batch, noise, time)
    assert torch.equal(clean, plain.compute_loss(batch, noise, time))
    assert not torch.allclose(noised.compute_loss(batch, noise, time), clean)


def test_inference_never_adds_noise(make_model, make_batch):
    plain, noised = _pair(make_model, std=1.0)
    batch = make_batch(plain)
    generator = torch.Generator().manual_seed(2)
    shape = (2, plain.config.action_horizon, plain.config.max_action_dim)
    start = torch.randn(shape, generator=generator)
    with torch.no_grad():
        expected = plain.sample(plain.make_observation(batch), start).actions
        actual = noised.sample(noised.make_observation(batch), start).actions
    assert torch.equal(actual, expected)


def test_the_prompt_state_cannot_be_noised():
    with pytest.raises(ValueError, match="state_noise_std noises the projected state"):
        get_config("tiny").replace(state_noise_std=0.1)
