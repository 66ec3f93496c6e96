"""Prefix-conditioned sampling (`action_prefix`, `sampler.Inpainting`): the chunk starts
with exactly the given actions, the other actions are denoised against them, the planned,
stepped and recomputed paths agree, and `TacVLAChunkPolicy` reads the prefix a broker sends."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tacvla import keys
from tacvla.model.inference import TacVLAChunkPolicy
from tacvla.serve.broker import ActionChunkBroker


def _sampled(model, make_batch, prefix=None, **kwargs):
    obs = model.make_observation(make_batch(model, 2, touching=True))
    generator = torch.Generator().manual_seed(3)
    shape = (2, model.config.action_horizon, model.config.max_action_dim)
    noise = torch.randn(shape, generator=generator)
    return model.sample(obs, noise=noise, action_prefix=prefix, **kwargs).actions


def test_the_chunk_starts_with_the_prefix_and_the_rest_follows_it(make_model, make_batch):
    model = make_model(action_horizon=10)
    free = _sampled(model, make_batch)
    prefix = free[:, 2:5] + 0.3  # three actions the free chunk would not start with
    conditioned = _sampled(model, make_batch, prefix)
    torch.testing.assert_close(conditioned[:, :3], prefix, atol=1e-5, rtol=1e-5)
    # the free actions see the prefix through attention: they differ from the free chunk's
    assert (conditioned[:, 3:] - free[:, 3:]).abs().max() > 1e-4


def test_planned_stepped_and_recomputed_paths_agree(make_model, make_batch):
    model = make_model(action_horizon=10)
    prefix = _sampled(model, make_batch)[:, 5:9]
    planned = _sampled(model, make_batch, prefix)
    stepped = _sampled(model, make_batch, prefix, fast=False)
    recomputed = _sampled(model, make_batch, prefix, use_kv_cache=False)
    torch.testing.assert_close(planned, stepped, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(planned, recomputed, atol=1e-5, rtol=1e-4)


def test_a_prefix_must_leave_actions_to_plan(make_model, make_batch):
    model = make_model(action_horizon=10)
    horizon = model.config.action_horizon
    with pytest.raises(ValueError, match="0 < K < the horizon"):
        _sampled(model, make_batch, torch.zeros(2, horizon, model.action_dim))
    with pytest.raises(ValueError, match="action_prefix: expected shape"):
        _sampled(model, make_batch, torch.zeros(2, 2, model.action_dim + 1))


def test_a_broker_with_commit_steps_hands_the_policy_its_unrun_actions(make_model, make_batch):
    policy = TacVLAChunkPolicy(make_model(action_horizon=10))
    frame = {
        key: value[0].numpy() if isinstance(value, torch.Tensor) else value[0]
        for key, value in make_batch(policy.model, 1, touching=True).items()
        if key in (*keys.IMAGE_KEYS, keys.STATE, keys.TACTILE, keys.PROMPT)
    }
    asked: list[np.ndarray | None] = []  # the prefix each inference was sent
    planned: list[np.ndarray] = []  # the chunk each inference returned
    infer = policy.infer

    def spying(observation):
        asked.append(observation.get(keys.ACTION_PREFIX))
        result = infer(observation)
        planned.append(np.asarray(result["actions"]))
        return result

    policy.infer = spying  # type: ignore[method-assign]
    broker = ActionChunkBroker(policy, execute_steps=4, commit_steps=3)
    actions = np.stack([broker.step(frame)["action"] for _ in range(8)])
    assert asked[0] is None and len(asked) == 2
    # the second inference was sent the first chunk's actions 4-6, the ones it did not run,
    # and its chunk, run from step 4 on, starts with them
    np.testing.assert_array_equal(asked[1], planned[0][4:7])
    np.testing.assert_allclose(actions[4:7], planned[0][4:7], atol=1e-5)


def test_evaluation_refuses_commit_steps_for_a_policy_that_would_ignore_them(make_model):
    from tacvla.evaluate.runner import _check_commits
    from tacvla.serve.testing import EchoPolicy

    with pytest.raises(ValueError, match="only an in-process TacVLA policy"):
        _check_commits(EchoPolicy(), "echo", 2)
    _check_commits(TacVLAChunkPolicy(make_model(action_horizon=10)), "tacvla", 2)
