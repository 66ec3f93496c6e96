"""Sampling, the KV cache, the flow-matching loss and a one-batch overfit."""

from __future__ import annotations

import pytest
import torch

from tacvla import keys
from tacvla.model import sampler
from tacvla.model.policy import TacVLAPolicyModel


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


def _padded_batch_and_zero_velocity(make_model, make_batch, monkeypatch, **overrides):
    """A model predicting velocity 0 and a batch of 2 whose last chunk step is padding. The
    fixed prediction isolates the loss masking from the model (action tokens attend to each
    other, so padded steps do change the prediction at real steps)."""
    model = make_model(**overrides)
    monkeypatch.setattr(  # (velocity, prefix output): what compute_loss reads
        model, "_forward", lambda prefix, x, t, kv_cache=None: (torch.zeros_like(x), None)
    )
    batch = make_batch(model, 2)
    batch[keys.ACTION_IS_PAD] = torch.zeros(2, model.config.action_horizon, dtype=torch.bool)
    batch[keys.ACTION_IS_PAD][:, -1] = True
    return model, batch


def test_loss_ignores_padded_chunk_steps_and_action_dims(make_model, make_batch, monkeypatch):
    model, batch = _padded_batch_and_zero_velocity(make_model, make_batch, monkeypatch)
    horizon = model.config.action_horizon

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


def test_loss_on_padded_steps_is_lerobots_mean_over_every_step(make_model, make_batch, monkeypatch):
    model, batch = _padded_batch_and_zero_velocity(
        make_model, make_batch, monkeypatch, loss_on_padded_steps=True
    )
    horizon = model.config.action_horizon
    noise = torch.randn(2, horizon, model.config.max_action_dim)
    time = torch.tensor([0.3, 0.8])
    loss = model.compute_loss(batch, noise=noise, time=time)
    normalized = model.action_normalizer.normalize(batch[keys.ACTION])
    # LeRobot: mse over (B, H, original action dims), padded steps included
    expected = ((noise[..., : model.action_dim] - normalized) ** 2).mean()
    torch.testing.assert_close(loss, expected)
    padded_step = batch[keys.ACTION].clone()
    padded_step[:, -1] += 100.0
    assert model.compute_loss({**batch, keys.ACTION: padded_step}, noise, time) > 10 * loss


def test_flow_time_is_beta_1_5_1_shifted_into_0_001_1():
    torch.manual_seed(0)
    t = TacVLAPolicyModel.sample_flow_time(20_000)
    assert t.shape == (20_000,) and t.min() >= 0.001 and t.max() <= 1.0
    # Beta(1.5, 1) has CDF x^1.5 (a uniform t would give x): check it at three points
    for x in (0.25, 0.5, 0.75):
        u = (x - 0.001) / 0.999
        assert abs((t <= x).float().mean().item() - u**1.5) < 0.01, x


def test_compute_loss_draws_its_flow_time_from_sample_flow_time(
    make_model, make_batch, monkeypatch
):
    model = make_model()
    seen = []

    def forward(prefix, x, t, kv_cache=None):
        seen.append(t)
        return torch.zeros_like(x), None

    monkeypatch.setattr(model, "_forward", forward)
    batch = make_batch(model, 3)
    torch.manual_seed(5)
    model.compute_loss(
        batch, noise=torch.zeros(3, model.config.action_horizon, model.config.max_action_dim)
    )
    torch.manual_seed(5)
    torch.testing.assert_close(seen[0], TacVLAPolicyModel.sample_flow_time(3))


@pytest.mark.parametrize("fast", [False, True])
def test_sampling_takes_ten_euler_steps_from_one_to_zero(fast, make_model, make_batch, monkeypatch):
    model = make_model()
    assert model.config.num_sampling_steps == 10
    times = []

    def velocity(prefix, x, t, kv_cache=None):
        times.append(round(float(t[0]), 6))
        return torch.ones_like(x)

    def planned_velocity(model, plan, x, mods):
        step = next(i for i, step_mods in enumerate(plan.modulation) if step_mods is mods)
        times.append(round(plan.times[step], 6))
        return torch.ones_like(x)

    if fast:
        monkeypatch.setattr(sampler, "velocity", planned_velocity)
    else:
        monkeypatch.setattr(model, "predict_velocity", velocity)
    obs = model.make_observation(make_batch(model, 1))
    noise = torch.zeros(1, model.config.action_horizon, model.config.max_action_dim)
    sample = model.sample(obs, noise=noise, fast=fast)
    assert times == [round(1.0 - i / 10, 6) for i in range(10)]  # dt = -1/10 from t = 1
    # x_0 = noise - sum(dt * v) with v = 1: exactly -1 everywhere before unnormalizing
    expected = model.action_normalizer.unnormalize(-torch.ones(1, noise.shape[1], model.action_dim))
    torch.testing.assert_close(sample.actions, expected)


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


def test_sampling_noise_scale_zero_is_deterministic_and_scales_the_start(make_model, make_batch):
    model = make_model(sampling_noise_scale=0.0)
    observation = model.make_observation(make_batch(model))
    first, second = (model.sample(observation).actions for _ in range(2))
    assert torch.equal(first, second)  # no random draw reaches the actions
    shape = (2, model.config.action_horizon, model.config.max_action_dim)
    torch.testing.assert_close(first, model.sample(observation, noise=torch.zeros(shape)).actions)
    noisy = make_model(sampling_noise_scale=1.0)
    assert not torch.equal(*(noisy.sample(observation).actions for _ in range(2)))


def test_a_regression_expert_samples_the_chunk_it_fit(make_model, make_batch):
    """`objective="regression"`: trained at (zero chunk, t = 1) and sampled in one step from
    zero noise, the expert returns the demonstrated chunk (a sign error, a second Euler step
    or a noisy start would not); a flow model trained the same steps does not."""

    def fit_and_sample(objective):
        torch.manual_seed(0)
        model = make_model(objective=objective, sampling_noise_scale=0.0).train()
        batch = make_batch(model, 2, touching=True)
        batch[keys.PROMPT] = ["Pick."] * 2
        optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)
        for _ in range(100):  # measured: the regression's error 0.04, the flow's 0.26
            loss = model.compute_loss(batch)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        model.eval()
        sampled = model.sample(model.make_observation(batch)).actions
        target = model.action_normalizer.normalize(batch[keys.ACTION].float())
        return (model.action_normalizer.normalize(sampled) - target).abs().mean().item()

    error = fit_and_sample("regression")
    assert error < 0.1, error
    assert fit_and_sample("flow") > 2 * error
