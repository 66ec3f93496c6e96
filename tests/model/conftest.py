"""Shared fixtures for the model tests: reduced-width configs and models that are not at
their zero-initialized starting point (adaRMS gates start closed, which would hide any
dependence of the actions on the prefix)."""

from __future__ import annotations

import pytest
import torch

from tacvla.model import build_policy_model, get_config
from tacvla.model.configs import ModelConfig
from tacvla.model.expert import AdaRMSNorm
from tacvla.model.fakes import fake_batch, fake_stats
from tacvla.model.policy import TacVLAPolicyModel

STATE_DIM, ACTION_DIM = 8, 7


def _make_model(
    config: ModelConfig | str = "tiny", seed: int = 0, stats=None, **overrides
) -> TacVLAPolicyModel:
    """A reduced-width model with randomized adaRMS layers, in eval mode (`stats`: default
    `fake_stats(STATE_DIM, ACTION_DIM)`)."""
    base = get_config(config).reduced() if isinstance(config, str) else config
    torch.manual_seed(seed)
    stats = fake_stats(STATE_DIM, ACTION_DIM) if stats is None else stats
    model = build_policy_model(base, stats, **overrides)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, AdaRMSNorm):
                module.dense.weight.normal_(0.0, 0.05)
                module.dense.bias.normal_(0.0, 0.5)
    return model.eval()


@pytest.fixture
def tiny_config() -> ModelConfig:
    return get_config("tiny").reduced()


@pytest.fixture
def make_model():
    """`make_model(config="tiny", seed=0, stats=None, **overrides)`: see `_make_model`."""
    return _make_model


def batch_for(model: TacVLAPolicyModel, batch_size: int = 2, **kwargs):
    """`fake_batch` with the model's state and action dimensions."""
    return fake_batch(model.config, batch_size, model.state_dim, model.action_dim, **kwargs)


@pytest.fixture
def make_batch():
    """`make_batch(model, batch_size=2, touching=False, seed=0)`."""
    return batch_for
