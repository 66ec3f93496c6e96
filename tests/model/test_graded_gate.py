"""The graded contact gate (tactile_mode="graded"): the binary gate's guarantees without
contact, a learned weight g in [0, 1] with contact, and gradients into that weight."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tacvla import keys
from tacvla.model.gate import MIN_GATE, ContactGate
from tacvla.model.inference import TacVLAChunkPolicy
from tacvla.model.lora import apply_lora


def _noise(model, batch_size: int = 2) -> torch.Tensor:
    shape = (batch_size, model.config.action_horizon, model.config.max_action_dim)
    return torch.randn(shape, generator=torch.Generator().manual_seed(7))


def _sample(model, batch, **kwargs):
    obs = model.make_observation(batch)
    return model.sample(obs, noise=_noise(model, obs.batch_size), **kwargs)


def _set_score(model, weight: tuple[float, float, float], bias: float) -> None:
    with torch.no_grad():
        model.gate.score.weight.copy_(torch.tensor([weight]))
        model.gate.score.bias.fill_(bias)


def _graded_twin(make_model, **overrides):
    """A graded model and a gated one with the same weights (the graded one adds the score)."""
    graded = make_model(tactile_mode="graded", **overrides)
    gated = make_model(tactile_mode="gated", **overrides)
    missing, unexpected = gated.load_state_dict(graded.state_dict(), strict=False)
    assert not missing and unexpected == ["gate.score.weight", "gate.score.bias"]
    return graded, gated


def test_no_contact_is_bitwise_the_binary_gate(make_model, make_batch):
    graded, gated = _graded_twin(make_model)
    _set_score(graded, (-3.0, 2.0, -1.0), 0.5)  # a trained-looking score must not matter
    free = make_batch(graded, 2, touching=False, seed=1)
    other = dict(free, **{keys.TACTILE: make_batch(graded, 2, seed=2)[keys.TACTILE]})
    a, b, ref = _sample(graded, free), _sample(graded, other), _sample(gated, free)
    assert not a.contact.any() and torch.equal(a.gate, torch.zeros(2))
    assert torch.equal(a.actions, b.actions)  # closed gate: tactile values never matter
    assert torch.equal(a.actions, ref.actions)  # and it is exactly the paper's closed gate


def test_fast_path_equals_masked_path_without_contact(make_model, make_batch):
    model = make_model(tactile_mode="graded")
    batch = make_batch(model, 2, touching=False, seed=1)
    kept = _sample(model, batch).actions
    dropped = _sample(model, batch, drop_closed_tactile=True).actions
    torch.testing.assert_close(dropped, kept, atol=1e-5, rtol=1e-5)


def test_pressure_changes_the_weight_and_the_actions(make_model, make_batch):
    model = make_model(tactile_mode="graded")
    _set_score(model, (-4.0, -4.0, -4.0), 6.0)  # trust harder presses less
    light = make_batch(model, 2, touching=True, seed=1)
    hard = dict(light, **{keys.TACTILE: light[keys.TACTILE] * 3.0})
    g_light, g_hard = _sample(model, light).gate, _sample(model, hard).gate
    assert torch.all(g_hard < g_light - 0.05), (g_light, g_hard)

    # The same map under two gate weights: g alone moves the actions.
    _set_score(model, (0.0, 0.0, 0.0), 3.0)
    high = _sample(model, light).actions
    _set_score(model, (0.0, 0.0, 0.0), -3.0)
    low = _sample(model, light).actions
    assert (high - low).abs().max() > 1e-3


def test_weight_interpolates_between_open_and_closed(make_model, make_batch):
    graded, gated = _graded_twin(make_model)
    touch = make_batch(graded, 2, touching=True, seed=1)
    obs = gated.make_observation(touch, contact=torch.tensor([False, False]))
    closed = gated.sample(obs, noise=_noise(gated)).actions
    opened = _sample(gated, touch).actions
    _set_score(graded, (0.0, 0.0, 0.0), 40.0)  # g rounds to 1: the open binary gate
    torch.testing.assert_close(_sample(graded, touch).actions, opened, atol=1e-5, rtol=1e-5)
    _set_score(graded, (0.0, 0.0, 0.0), -40.0)  # g ~ 0: touch is nearly ignored
    nearly_closed = _sample(graded, touch).actions
    assert (nearly_closed - closed).abs().max() < 0.05 * (opened - closed).abs().max()


def test_gate_parameters_get_gradients(make_model, make_batch):
    model = make_model(tactile_mode="graded").train()
    _set_score(model, (0.5, -0.5, 0.2), 1.0)
    model.compute_loss(make_batch(model, 2, touching=True)).backward()
    for param in (model.gate.score.weight, model.gate.score.bias):
        assert param.grad is not None and torch.isfinite(param.grad).all()
        assert param.grad.abs().sum() > 0


@pytest.mark.parametrize("score", [(0.0, 0.0, 0.0, math.log(19.0)), (80.0, -80.0, 80.0, -50.0)])
def test_weight_is_in_unit_interval_and_finite_for_extreme_maps(score):
    gate = ContactGate("graded")
    with torch.no_grad():
        gate.score.weight.copy_(torch.tensor([score[:3]]))
        gate.score.bias.fill_(score[3])
    maps = torch.stack(
        [
            torch.full(keys.TACTILE_SHAPE, 255.0),  # saturated pad
            torch.zeros(keys.TACTILE_SHAPE),  # nothing pressed, contact forced on
            torch.full(keys.TACTILE_SHAPE, 1e30),  # far beyond the ADC range
        ]
    )
    activity = (maps > 20.0).flatten(1).sum(-1).float()
    contact = torch.tensor([True, True, True])
    out = gate(torch.randn(3, 36, 8), contact, maps, activity)
    assert torch.isfinite(out.weight).all() and torch.isfinite(out.tokens).all()
    assert torch.all((out.weight >= 0) & (out.weight <= 1))
    assert out.key_bias is not None and torch.isfinite(out.key_bias).all()
    assert torch.all(out.key_bias >= math.log(MIN_GATE) - 1e-6) and torch.all(out.key_bias <= 0)
    closed = gate(torch.randn(3, 36, 8), ~contact, maps, activity)
    assert torch.equal(closed.weight, torch.zeros(3)) and torch.all(closed.tokens == 0)
    assert torch.equal(closed.key_bias, torch.zeros(3, 36))


def test_starts_near_the_paper_gate(make_model, make_batch):
    model = make_model(tactile_mode="graded")
    assert torch.allclose(
        _sample(model, make_batch(model, 2, touching=True)).gate, 0.95 * torch.ones(2)
    )


def test_chunk_policy_reports_the_weight(make_model, make_batch):
    model = make_model(tactile_mode="graded")
    policy = TacVLAChunkPolicy(model)
    for touching, expected in ((False, 0.0), (True, 0.95)):
        batch = make_batch(model, 1, touching=touching)
        frame = {k: np.asarray(v[0]) for k, v in batch.items() if k != keys.PROMPT}
        del frame[keys.ACTION], frame[keys.ACTION_IS_PAD]
        frame[keys.PROMPT] = batch[keys.PROMPT][0]
        result = policy.infer(frame)
        assert result["contact"] is touching
        assert result["gate"] == pytest.approx(expected, abs=1e-5)


def test_lora_trains_the_gate_fully(make_model):
    model = apply_lora(make_model("pi05", tactile_mode="graded"))
    assert model.gate.score.weight.requires_grad and model.gate.score.bias.requires_grad


def test_open_tokens_are_scaled_by_the_weight(make_model, make_batch):
    model = make_model(tactile_mode="graded")
    _set_score(model, (0.0, 0.0, 0.0), 0.0)  # g = 0.5
    obs = model.make_observation(make_batch(model, 2, touching=True))
    prefix = model.embed_prefix(obs)
    n = model.config.tactile.num_tokens
    encoded = model.tactile_encoder(model.tactile_normalizer.normalize(obs.tactile))
    torch.testing.assert_close(prefix.gate, torch.full((2,), 0.5))
    torch.testing.assert_close(prefix.tokens[:, -n:], 0.5 * encoded)
    assert torch.allclose(prefix.key_bias[:, -n:], torch.full((2, n), math.log(0.5)))
    assert torch.all(prefix.key_bias[:, :-n] == 0)
