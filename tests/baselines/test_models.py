"""Behaviour shared by both baselines, parameterized over the method."""

import pytest
import torch
from baseline_fakes import ACTION_MAX, ACTION_MIN, HORIZON, METHODS, build_tiny, fake_batch

from tacvla import keys
from tacvla.baselines.config import NoiseConfig


def _loss(model, batch, seed=0):
    torch.manual_seed(seed)  # same noise, diffusion steps and crops for both calls
    return model.compute_loss(batch)


@pytest.mark.parametrize("method", METHODS)
def test_loss_and_sample_shapes(method):
    model = build_tiny(method)
    batch = fake_batch(batch_size=3)
    loss = model.compute_loss(batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    assert all(p.grad is not None for p in model.parameters() if p.requires_grad)
    actions = model.eval().sample_actions({k: v for k, v in batch.items() if k != keys.ACTION})
    assert actions.shape == (3, HORIZON, len(ACTION_MIN))


@pytest.mark.parametrize("method", METHODS)
def test_padded_steps_do_not_change_the_loss(method):
    model = build_tiny(method)
    batch = fake_batch()
    batch[keys.ACTION_IS_PAD][:, 10:] = True
    base = _loss(model, batch)
    changed = dict(batch, **{keys.ACTION: batch[keys.ACTION].clone()})
    changed[keys.ACTION][:, 10:] += 5.0
    torch.testing.assert_close(_loss(model, changed), base)
    changed[keys.ACTION][:, 3] += 5.0  # a real step does count
    assert not torch.allclose(_loss(model, changed), base)


@pytest.mark.parametrize("method", METHODS)
def test_observations_condition_the_prediction(method):
    model = build_tiny(method)
    batch = fake_batch()
    base = _loss(model, batch)
    for key in (keys.STATE, keys.TACTILE):
        changed = dict(batch, **{key: batch[key] * 0.5})
        assert not torch.allclose(_loss(model, changed), base), key


@pytest.mark.parametrize("method", METHODS)
def test_sampling_is_deterministic_for_a_generator_and_in_range(method):
    model = build_tiny(method).eval()
    batch = fake_batch(batch_size=2)

    def sample(seed):
        return model.sample_actions(batch, generator=torch.Generator().manual_seed(seed))

    first = sample(0)
    torch.testing.assert_close(sample(0), first, rtol=0, atol=0)
    assert not torch.allclose(sample(1), first)
    low, high = torch.tensor(ACTION_MIN), torch.tensor(ACTION_MAX)
    # clip_sample keeps the normalized chunk in [-1, 1], i.e. actions within the data bounds
    assert ((first >= low - 1e-4) & (first <= high + 1e-4)).all()
    assert (first[..., 3] == ACTION_MIN[3]).all()  # the constant dimension stays constant
    assert first[..., 2].min() > 9.9  # not left in normalized units


def _overfit(model, steps, lr):
    batch = fake_batch(batch_size=2)

    def held_out_loss():  # fixed noise draws, so the two evaluations compare like with like
        with torch.no_grad():
            return sum(_loss(model, batch, seed).item() for seed in range(4)) / 4

    before = held_out_loss()
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr)
    losses = []
    for _ in range(steps):
        loss = model.compute_loss(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    return before, held_out_loss(), losses


@pytest.mark.parametrize("method", METHODS)
def test_a_small_model_overfits_one_batch(method):
    """Sample prediction (DP3's default) memorizes one batch in a few dozen steps; Diffusion
    Policy's epsilon prediction needs hundreds (the slow test below), so the fast check
    trains both encoders and the U-Net with sample prediction."""
    torch.manual_seed(0)
    model = build_tiny(method, noise=NoiseConfig(prediction_type="sample", scheduler="ddim"))
    before, after, _ = _overfit(model, steps=60, lr=3e-3)
    assert after < before / 10, (before, after)


@pytest.mark.slow
def test_diffusion_policy_overfits_one_batch_with_epsilon_prediction():
    """Measured: the training loss falls ~15x in 800 steps (~1 min on one core), while the
    loss on fresh noise draws falls only ~3x: the tiny U-Net memorizes the noise it saw."""
    torch.manual_seed(0)
    model = build_tiny("diffusion_policy").eval()  # eval: no random crops
    _, _, losses = _overfit(model, steps=800, lr=1e-3)
    start, end = sum(losses[:20]) / 20, sum(losses[-20:]) / 20
    assert end < start / 5, (start, end)


@pytest.mark.parametrize(("objective", "steps"), [("regression", 300), ("flow", 800)])
def test_the_unet_trained_by_another_objective_samples_the_chunk_it_fit(objective, steps):
    """The diagnostic objectives (`NoiseConfig.objective`): after overfitting one batch, the
    sampler returns that batch's chunks (a sign or time-scale error in the flow's Euler
    steps, or sampling a regressor from noise, would not)."""
    torch.manual_seed(0)
    model = build_tiny("dp3", noise=NoiseConfig(objective=objective, inference_steps=10))
    batch = fake_batch(batch_size=2)
    _overfit(model, steps=steps, lr=3e-3)  # measured: the flow's error 0.12 at 300 steps
    observations = {k: v for k, v in batch.items() if k != keys.ACTION}
    sampled = model.eval().sample_actions(observations)
    scale = torch.tensor(ACTION_MAX) - torch.tensor(ACTION_MIN)
    error = ((sampled - batch[keys.ACTION]) / scale.clamp_min(1e-6)).abs()[..., :3]
    assert error.mean() < 0.05, error.mean()
