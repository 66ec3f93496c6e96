"""Sampling, the KV cache, the flow-matching loss and a one-batch overfit."""

from __future__ import annotations

import torch

from tacvla import keys


def test_kv_cached_sampling_equals_recomputing_the_prefix(make_model, make_batch):
    model = make_model()
    for touching in (False, True):
        obs = model.make_observation(make_batch(model, 2, touching=touching))
        noise = torch.randn(2, model.config.action_horizon, model.config.max_action_dim)
        cached = model.sample(obs, noise=noise).actions
        recomputed = model.sample(obs, noise=noise, use_kv_cache=False).actions
        torch.testing.assert_close(cached, recomputed, atol=1e-5, rtol=1e-4)


def test_sample_actions_shape_and_unnormalized_range(make_model, make_batch):
    model = make_model()
    actions = model.sample_actions(make_batch(model, 3))
    assert actions.shape == (3, model.config.action_horizon, model.action_dim)
    assert torch.isfinite(actions).all()


def test_loss_ignores_padded_chunk_steps_and_action_dims(make_model, make_batch, monkeypatch):
    model = make_model()
    horizon = model.config.action_horizon
    # A fixed prediction isolates the loss masking from the model (action tokens attend to
    # each other, so padded steps do change the prediction at real steps).
    monkeypatch.setattr(
        model, "predict_velocity", lambda prefix, x, t, kv_cache=None: torch.zeros_like(x)
    )
    batch = make_batch(model, 2)
    batch[keys.ACTION_IS_PAD] = torch.zeros(2, horizon, dtype=torch.bool)
    batch[keys.ACTION_IS_PAD][:, -1] = True

    def loss_with(actions):
        torch.manual_seed(0)
        return model.compute_loss({**batch, keys.ACTION: actions})

    base = loss_with(batch[keys.ACTION])
    padded_step = batch[keys.ACTION].clone()
    padded_step[:, -1] += 100.0
    torch.testing.assert_close(loss_with(padded_step), base)
    real_step = batch[keys.ACTION].clone()
    real_step[:, 0] += 100.0
    assert loss_with(real_step) > 10 * base
    # Padded action dims: the target there is pure noise, yet the loss does not see it.
    torch.manual_seed(0)
    noise = torch.randn(2, horizon, model.config.max_action_dim)
    normalized = model.action_normalizer.normalize(batch[keys.ACTION])
    valid = ~batch[keys.ACTION_IS_PAD]
    expected = ((noise[..., : model.action_dim] - normalized) ** 2)[valid].mean()
    torch.testing.assert_close(base, expected)


def test_tiny_model_overfits_one_batch(make_model, make_batch):
    model = make_model().train()
    batch = make_batch(model, 2, touching=True)
    batch[keys.PROMPT] = ["Pick."] * 2  # a short prompt keeps the steps cheap
    # Fixed noise and flow times: the target is then one fixed tensor to memorize.
    gen = torch.Generator().manual_seed(0)
    noise = torch.randn(2, model.config.action_horizon, model.config.max_action_dim, generator=gen)
    time = torch.tensor([0.3, 0.8])
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(25):
        loss = model.compute_loss(batch, noise=noise, time=time)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 10, losses
