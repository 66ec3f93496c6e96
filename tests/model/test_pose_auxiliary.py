"""The training-only auxiliary pose loss (`pose_auxiliary_weight`): it adds the pose
regression to the flow-matching loss, trains the backbone through the state token, needs the
pose only in training batches, and never changes what the policy does at inference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tacvla import keys
from tacvla.methods import get_method
from tacvla.model import load_pretrained, save_pretrained
from tacvla.model.attention import attention_mask
from tacvla.model.configs import POSE_HEAD
from tacvla.model.fakes import fake_stats

POSE_DIM = 9
WEIGHT = 0.5


def _stats():
    stats = fake_stats(8, 7)
    full = np.ones(POSE_DIM)
    stats[keys.ENVIRONMENT_STATE] = {"q01": (-2 * full).tolist(), "q99": (2 * full).tolist()}
    return stats


def _with_pose(batch, seed=0):
    pose = torch.rand(2, POSE_DIM, generator=torch.Generator().manual_seed(seed)) * 4 - 2
    return {**batch, keys.ENVIRONMENT_STATE: pose}


def _fixed_noise_and_time(model):
    generator = torch.Generator().manual_seed(1)
    shape = (2, model.config.action_horizon, model.config.max_action_dim)
    return torch.randn(shape, generator=generator), torch.tensor([0.3, 0.8])


def _pair(make_model, source="output"):
    """The same weights with and without the auxiliary loss."""
    plain = make_model(stats=_stats(), state_input="token")
    auxiliary = make_model(
        stats=_stats(),
        state_input="token",
        pose_auxiliary_weight=WEIGHT,
        pose_auxiliary_source=source,
    )
    missing, unexpected = auxiliary.load_state_dict(plain.state_dict(), strict=False)
    assert unexpected == [] and all(name.startswith("pose_") for name in missing)
    return plain, auxiliary


@pytest.mark.parametrize("source", ["output", "values"])
def test_loss_adds_the_weighted_pose_regression(make_model, make_batch, source):
    plain, auxiliary = _pair(make_model, source)
    batch = _with_pose(make_batch(plain))
    noise, time = _fixed_noise_and_time(plain)
    flow = plain.compute_loss(batch, noise, time)
    total = auxiliary.compute_loss(batch, noise, time)
    # The pose target, by hand: the head on the state token's last-layer output.
    observation = auxiliary.make_observation(batch)
    prefix = auxiliary.embed_prefix(observation)
    mask = attention_mask(torch.zeros_like(prefix.positions), prefix.attendable)
    prefix_out, _, layers_kv = auxiliary.paligemma_with_expert(
        prefix.tokens, None, mask, prefix.positions, key_bias=prefix.key_bias
    )
    state_token = prefix_out[:, prefix.state_token_index]  # (B, D)
    if source == "values":  # its last layer's attention values, (B, KV * hd)
        state_token = layers_kv[-1][1][:, :, prefix.state_token_index].flatten(1)
    target = batch[keys.ENVIRONMENT_STATE] / 2  # quantile [-2, 2] -> [-1, 1]
    by_hand = ((auxiliary.pose_head(state_token) - target) ** 2).mean()
    torch.testing.assert_close(total, flow + WEIGHT * by_hand, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("source", ["output", "values"])
def test_pose_gradient_reaches_the_vision_tower(make_model, make_batch, source):
    _, auxiliary = _pair(make_model, source)
    batch = _with_pose(make_batch(auxiliary))
    noise, time = _fixed_noise_and_time(auxiliary)
    prefix = auxiliary.embed_prefix(auxiliary.make_observation(batch))
    _, pose_features = auxiliary._forward(prefix, noise, time)
    auxiliary.pose_loss(batch, pose_features).backward()
    vision = auxiliary.paligemma_with_expert.paligemma.model.vision_tower
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in vision.parameters())
    assert auxiliary.pose_head.weight.grad.abs().sum() > 0
    assert auxiliary.action_out_proj.weight.grad is None  # the pose never reaches the actions


def test_training_batches_need_the_pose_and_inference_does_not(make_model, make_batch):
    plain, auxiliary = _pair(make_model)
    batch = make_batch(auxiliary)
    with pytest.raises(ValueError, match="record the demonstrations with the object pose"):
        auxiliary.compute_loss(batch)
    with pytest.raises(ValueError, match=r"expected shape \(2, 9\)"):
        auxiliary.compute_loss({**batch, keys.ENVIRONMENT_STATE: torch.zeros(2, 3)})
    noise, _ = _fixed_noise_and_time(plain)
    # The head is training-only: same weights, same actions, and no pose asked for.
    torch.testing.assert_close(
        auxiliary.sample_actions(batch, noise=noise), plain.sample_actions(batch, noise=noise)
    )


def test_only_a_state_token_model_can_take_the_loss(make_model):
    with pytest.raises(ValueError, match="set state_input='token'"):
        make_model(stats=_stats(), pose_auxiliary_weight=1.0)


def test_the_data_spec_trains_on_the_pose_while_evaluation_never_observes_it():
    method = get_method("tacvla")
    overrides = {"state_input": "token", "pose_auxiliary_weight": 1.0}
    assert method.data_spec(method.model_config("tiny", overrides)).environment_state
    assert not method.data_spec(method.model_config("tiny", {})).environment_state
    assert not method.environment_state  # what `EnvNeeds` gives the evaluation env
    assert POSE_HEAD in method.model_config("tiny", overrides).fully_trained_modules


def test_round_trip_keeps_the_pose_head(tmp_path, make_model, make_batch):
    _, auxiliary = _pair(make_model)
    save_pretrained(auxiliary, tmp_path / "ckpt")
    loaded = load_pretrained(tmp_path / "ckpt")
    torch.testing.assert_close(loaded.pose_head.weight, auxiliary.pose_head.weight)
    batch = _with_pose(make_batch(auxiliary))
    noise, time = _fixed_noise_and_time(auxiliary)
    torch.testing.assert_close(
        loaded.compute_loss(batch, noise, time), auxiliary.compute_loss(batch, noise, time)
    )
