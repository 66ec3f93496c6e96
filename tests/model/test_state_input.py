"""The state as one projected prefix token (`state_input="token"`) and the diagnostic
privileged object pose (`privileged_state`): both must really reach the actions."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tacvla import keys
from tacvla.model.configs import STATE_PROJECTION
from tacvla.model.fakes import fake_stats

POSE_DIM = 9


def _actions(model, batch, seed=0):
    noise = torch.randn(
        len(batch[keys.PROMPT]),
        model.config.action_horizon,
        model.config.max_action_dim,
        generator=torch.Generator().manual_seed(seed),
    )
    return model.sample_actions(batch, noise=noise)


def test_token_state_leaves_the_prompt_and_takes_one_prefix_token(make_model, make_batch):
    digits = make_model(state_input="prompt")
    token = make_model(state_input="token")
    batch = make_batch(token)
    digit_obs, token_obs = digits.make_observation(batch), token.make_observation(batch)
    # The prompt is the instruction alone: far shorter than with 8 three-digit state bins.
    assert token_obs.prompt_mask.sum(1).max() < digit_obs.prompt_mask.sum(1).min() - 8
    decoded = token.tokenizer.decode(token_obs.prompt_tokens[0].tolist())
    assert "State" not in decoded and decoded.strip() == batch[keys.PROMPT][0]
    prefix = token.embed_prefix(token_obs)
    used = int(token_obs.prompt_mask.any(0).nonzero().max()) + 1
    images = len(token.config.cameras) * token.config.vision.tokens_per_image
    assert prefix.tokens.shape[1] == images + used + 1 + token.config.num_tactile_tokens
    assert token.config.prefix_len == digits.config.prefix_len + 1
    expert = make_model(state_input="expert")
    expert_obs = expert.make_observation(batch)
    assert expert.embed_prefix(expert_obs).tokens.shape[1] == prefix.tokens.shape[1] - 1


@pytest.mark.parametrize("state_input", ["token", "expert"])
def test_projected_state_reaches_the_actions(make_model, make_batch, state_input):
    model = make_model(state_input=state_input)
    batch = make_batch(model)
    moved = {**batch, keys.STATE: batch[keys.STATE].flip(0)}
    before, after = _actions(model, batch), _actions(model, moved)
    assert (before - after).abs().max() > 1e-3
    # ... through its projection only: zero it and the state no longer matters
    with torch.no_grad():
        model.state_proj.weight.zero_()
    torch.testing.assert_close(_actions(model, batch), _actions(model, moved))


def test_state_projection_trains_fully_under_lora(tiny_config):
    for mode in ("token", "expert"):
        assert STATE_PROJECTION in tiny_config.replace(state_input=mode).fully_trained_modules
    assert STATE_PROJECTION not in tiny_config.fully_trained_modules


def _privileged_model(make_model):
    stats = fake_stats(8, 7)
    full = np.ones(POSE_DIM)
    stats[keys.ENVIRONMENT_STATE] = {"q01": (-full).tolist(), "q99": full.tolist(),
                                     "mean": (0 * full).tolist(), "std": full.tolist()}  # fmt: skip
    return make_model(stats=stats, privileged_state=True, state_input="token")


def test_privileged_pose_is_appended_to_the_state_and_required(make_model, make_batch):
    model = _privileged_model(make_model)
    batch = make_batch(model)
    pose = torch.linspace(-0.5, 0.5, POSE_DIM).repeat(2, 1)
    observation = model.make_observation({**batch, keys.ENVIRONMENT_STATE: pose})
    state_dim = model.state_dim
    torch.testing.assert_close(observation.state[:, state_dim : state_dim + POSE_DIM], pose)
    with_pose = _actions(model, {**batch, keys.ENVIRONMENT_STATE: pose})
    assert (
        with_pose - _actions(model, {**batch, keys.ENVIRONMENT_STATE: -pose})
    ).abs().max() > 1e-3
    with pytest.raises(ValueError, match="environment_state"):
        model.make_observation(batch)
    with pytest.raises(ValueError, match=r"expected shape \(2, 9\)"):
        model.make_observation({**batch, keys.ENVIRONMENT_STATE: pose[:, :3]})
