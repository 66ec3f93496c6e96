"""The contact gate's promises, checked on sampled actions with fixed noise."""

from __future__ import annotations

import pytest
import torch

from tacvla import keys


def _batches(make_batch, model, touching: bool):
    """Two batches equal except for their tactile maps (both on the same side of contact)."""
    a = make_batch(model, 2, touching=touching, seed=1)
    b = dict(a)
    other = make_batch(model, 2, touching=touching, seed=2)
    b[keys.TACTILE] = other[keys.TACTILE]
    assert not torch.equal(a[keys.TACTILE], b[keys.TACTILE])
    return a, b


def _sample(model, batch, **kwargs):
    noise = torch.randn(
        2, model.config.action_horizon, model.config.max_action_dim,
        generator=torch.Generator().manual_seed(7),
    )  # fmt: skip
    return model.sample(model.make_observation(batch), noise=noise, **kwargs)


def test_closed_gate_actions_do_not_depend_on_tactile_values(make_model, make_batch):
    model = make_model()
    a, b = _batches(make_batch, model, touching=False)
    sa, sb = _sample(model, a), _sample(model, b)
    assert not sa.contact.any() and not sb.contact.any()
    assert torch.equal(sa.actions, sb.actions)  # bitwise


def test_open_gate_actions_depend_on_tactile_values(make_model, make_batch):
    model = make_model()
    a, b = _batches(make_batch, model, touching=True)
    sa, sb = _sample(model, a), _sample(model, b)
    assert sa.contact.all() and sb.contact.all()
    assert (sa.actions - sb.actions).abs().max() > 1e-4


def test_ungated_mode_depends_on_touch_even_without_contact(make_model, make_batch):
    # A threshold above every value: hard presses that the detector does not call contact.
    model = make_model(tactile_mode="ungated", **{"tactile.contact_threshold": 1000.0})
    a = make_batch(model, 2, seed=1)
    b = dict(a)
    a[keys.TACTILE] = torch.rand(2, *keys.TACTILE_SHAPE, generator=torch.Generator().manual_seed(1))
    b[keys.TACTILE] = 200 * a[keys.TACTILE]
    sa, sb = _sample(model, a), _sample(model, b)
    assert not sa.contact.any() and not sb.contact.any()
    assert (sa.actions - sb.actions).abs().max() > 1e-3


@pytest.mark.parametrize("touching", [False, True])
def test_no_tactile_mode_never_depends_on_touch(touching, make_model, make_batch):
    model = make_model(tactile_mode="none")
    assert model.tactile_encoder is None
    a, b = _batches(make_batch, model, touching=touching)
    assert torch.equal(_sample(model, a).actions, _sample(model, b).actions)


def test_dropping_closed_tactile_tokens_equals_masking_them(make_model, make_batch):
    model = make_model()
    a, _ = _batches(make_batch, model, touching=False)
    kept = _sample(model, a).actions
    dropped = _sample(model, a, drop_closed_tactile=True).actions
    torch.testing.assert_close(dropped, kept, atol=1e-5, rtol=1e-5)


def test_dropping_is_skipped_when_any_sample_is_in_contact(make_model, make_batch):
    model = make_model()
    batch = make_batch(model, 2, touching=True)
    prefix = model.embed_prefix(model.make_observation(batch), drop_closed_tactile=True)
    assert (
        prefix.tokens.shape[1] == model.embed_prefix(model.make_observation(batch)).tokens.shape[1]
    )


def test_action_positions_do_not_move_with_contact(make_model, make_batch):
    model = make_model()
    batch = make_batch(model, 2, seed=3)
    pressed = dict(batch, **{keys.TACTILE: batch[keys.TACTILE] + 200.0})
    free, touch = model.make_observation(batch), model.make_observation(pressed)
    for drop in (False, True):
        p_free, p_touch = model.embed_prefix(free, drop), model.embed_prefix(touch, drop)
        assert not p_free.contact.any() and p_touch.contact.all()
        _, pos_free = model._suffix_layout(p_free)
        _, pos_touch = model._suffix_layout(p_touch)
        assert torch.equal(pos_free, pos_touch)
    # The tactile slots sit after the images and prompt: 36 positions before the actions.
    assert torch.equal(p_touch.next_position - p_touch.positions[:, -37], torch.tensor([37, 37]))


def test_closed_gate_zeroes_tokens_and_masks_them(make_model, make_batch):
    model = make_model()
    obs = model.make_observation(make_batch(model, 2))
    prefix = model.embed_prefix(obs)
    n = model.config.tactile.num_tokens
    assert torch.all(prefix.tokens[:, -n:] == 0)
    assert not prefix.attendable[:, -n:].any()


def test_caller_supplied_contact_overrides_detector(make_model, make_batch):
    model = make_model()
    batch = make_batch(model, 2, touching=False)
    forced = model.make_observation(batch, contact=torch.tensor([True, False]))
    assert model.embed_prefix(forced).contact.tolist() == [True, False]
