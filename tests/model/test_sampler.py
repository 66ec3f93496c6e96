"""The planned sampler (`tacvla.model.sampler`) computes what stepping through
`predict_velocity` computes, with and without the KV cache, for every prefix layout."""

from __future__ import annotations

import shutil

import pytest
import torch

from tacvla import keys
from tacvla.model import sampler
from tacvla.model.attention import attention_mask
from tacvla.model.bench import _frame as bench_frame
from tacvla.model.fakes import fake_batch
from tacvla.model.lora import apply_lora, merge_lora
from tacvla.serve.server import ServeArgs, _load_policy

CASES = {
    "gated": ("tiny", {}),
    "graded": ("tiny", {"tactile_mode": "graded"}),
    "no-tactile": ("tiny", {"tactile_mode": "none"}),
    "state-token": ("tiny", {"state_input": "token"}),
    "state-expert": ("tiny", {"state_input": "expert"}),
    "gemma3": ("gemma3-270m", {}),
}


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("touching", [False, True])
def test_planned_sampling_equals_stepping_through_predict_velocity(
    case, touching, make_model, make_batch
):
    name, overrides = CASES[case]
    model = make_model(name, **overrides)
    batch = make_batch(model, 2, touching=touching)
    # Prompts of different lengths: padding inside the prefix, masked keys in every step.
    batch[keys.PROMPT] = ["Pick.", "Press the clip and pull the object out."]
    obs = model.make_observation(batch)
    noise = torch.randn(2, model.config.action_horizon, model.config.max_action_dim)
    planned = model.sample(obs, noise=noise).actions
    stepped = model.sample(obs, noise=noise, fast=False).actions
    recomputed = model.sample(obs, noise=noise, use_kv_cache=False).actions
    torch.testing.assert_close(planned, stepped, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(planned, recomputed, atol=1e-5, rtol=1e-4)
    # The comparison can fail: a different noise moves the actions far beyond the tolerance.
    other = model.sample(obs, noise=noise + 0.5).actions
    assert (other - planned).abs().max() > 1e-2


def test_dropped_closed_tactile_tokens_give_the_masked_actions(make_model, make_batch):
    model = make_model()
    obs = model.make_observation(make_batch(model, 2, touching=False))
    noise = torch.randn(2, model.config.action_horizon, model.config.max_action_dim)
    dropped = model.sample(obs, noise=noise, drop_closed_tactile=True).actions
    masked = model.sample(obs, noise=noise, fast=False).actions
    torch.testing.assert_close(dropped, masked, atol=1e-5, rtol=1e-4)


def test_plan_precomputes_one_modulation_per_norm_and_step(make_model, make_batch):
    model = make_model()
    obs = model.make_observation(make_batch(model, 2))
    prefix = model.embed_prefix(obs)
    cache = sampler.fill_kv_cache(model, prefix)
    plan = sampler.SuffixPlan.build(model, prefix, cache, steps=4)
    depth, horizon = model.config.expert.depth, model.config.action_horizon
    assert plan.times == [1.0, 0.75, 0.5, 0.25]
    assert len(plan.modulation) == 4 and all(len(m) == 2 * depth + 1 for m in plan.modulation)
    assert plan.bias.shape == (2, 1, 1, prefix.tokens.shape[1] + horizon)  # one row, shared
    # The buffers start with the cache: the prefix's keys are not recomputed per step.
    for (k, v), keys_, values in zip(cache, plan.keys, plan.values, strict=True):
        torch.testing.assert_close(keys_[:, :, : k.shape[2]], k)
        torch.testing.assert_close(values[:, :, : v.shape[2]], v)
    # The modulation of a step is its norm's dense layer applied to that step's time.
    cond_dim = model.config.expert.width
    time = torch.full((2,), plan.times[1])
    _, cond = model.embed_suffix(torch.zeros(2, horizon, model.config.max_action_dim), time)
    norm = model.paligemma_with_expert.gemma_expert.model.layers[0].input_layernorm
    scale, shift, gate = norm.dense(cond).view(2, 3, 1, cond_dim).unbind(1)
    for expected, got in zip((1 + scale, shift, gate), plan.modulation[1][0], strict=True):
        torch.testing.assert_close(got, expected)


def test_kv_cache_fill_skips_only_what_nothing_reads(make_model, make_batch):
    """The fill's last layer gives keys only and its mask is one shared row: every cache
    entry a later query can attend to is what the full pass under the dense mask gives."""
    model = make_model()
    batch = make_batch(model, 2, touching=False)  # closed gate: tactile tokens kept, masked
    batch[keys.PROMPT] = ["Pick.", "Press the clip and pull the object out."]  # padding
    prefix = model.embed_prefix(model.make_observation(batch))
    attendable = prefix.attendable  # (B, P)
    assert not attendable.all()
    mask = attention_mask(torch.zeros_like(prefix.positions), attendable)  # (B, P, P)
    _, _, full = model.paligemma_with_expert(prefix.tokens, None, mask, prefix.positions)
    for (k, v), (k_full, v_full) in zip(sampler.fill_kv_cache(model, prefix), full, strict=True):
        for cached, reference in ((k, k_full), (v, v_full)):  # (B, KV, P, hd)
            torch.testing.assert_close(
                cached.transpose(1, 2)[attendable], reference.transpose(1, 2)[attendable]
            )


def test_planned_sampling_goes_through_lora_adapters(make_model, make_batch):
    model = apply_lora(make_model("pi05")).eval()  # adapters on the backbone and the expert
    with torch.no_grad():  # lora_B starts at zero: make the adapters change the outputs
        for name, param in model.named_parameters():
            if ".lora_B." in name:
                param.normal_(0.0, 0.1)
    obs = model.make_observation(make_batch(model, 2, touching=True))
    noise = torch.randn(2, model.config.action_horizon, model.config.max_action_dim)
    planned = model.sample(obs, noise=noise).actions
    torch.testing.assert_close(
        planned, model.sample(obs, noise=noise, fast=False).actions, atol=1e-5, rtol=1e-4
    )
    assert (planned - merge_lora(model).sample(obs, noise=noise).actions).abs().max() < 1e-4


def _plan(model, obs):
    prefix = model.embed_prefix(obs)
    return sampler.SuffixPlan.build(model, prefix, sampler.fill_kv_cache(model, prefix), 2)


def test_small_expert_layers_stack_their_projections_and_large_ones_do_not(
    make_model, make_batch, monkeypatch
):
    model = make_model()
    obs = model.make_observation(make_batch(model, 2, touching=True))
    noise = torch.randn(2, model.config.action_horizon, model.config.max_action_dim)
    assert all(p.stacked is not None for p in _plan(model, obs).projections)
    stacked = model.sample(obs, noise=noise).actions
    monkeypatch.setattr(sampler, "STACK_MAX_ELEMENTS", 0)  # every layer "large"
    assert all(p.stacked is None for p in _plan(model, obs).projections)
    torch.testing.assert_close(model.sample(obs, noise=noise).actions, stacked)


def test_a_weight_changed_between_chunks_reaches_the_next_chunk(make_model, make_batch):
    # The stacks are rebuilt per chunk: an in-place write through `.data` (what peft's merge
    # and some optimizers do, invisible to a tensor's version counter) is never missed.
    model = make_model()
    obs = model.make_observation(make_batch(model, 2, touching=True))
    noise = torch.randn(2, model.config.action_horizon, model.config.max_action_dim)
    before = model.sample(obs, noise=noise).actions
    layer = sampler.expert_layers(model)[0]
    layer.self_attn.v_proj.weight.data.normal_(0.0, 0.5)
    after = model.sample(obs, noise=noise).actions
    assert (after - before).abs().max() > 1e-3
    torch.testing.assert_close(after, model.sample(obs, noise=noise, fast=False).actions)


@pytest.mark.skipif(
    shutil.which("g++") is None and shutil.which("c++") is None,
    reason="torch.compile on CPU needs a C++ compiler",
)
def test_compiled_steps_give_the_eager_actions(make_model, make_batch, monkeypatch):
    model = make_model()
    obs = model.make_observation(make_batch(model, 1, touching=True))
    noise = torch.randn(1, model.config.action_horizon, model.config.max_action_dim)
    eager = model.sample(obs, noise=noise, num_steps=2).actions
    compiled = model.sample(obs, noise=noise, num_steps=2, compiled=True).actions
    torch.testing.assert_close(compiled, eager, atol=1e-5, rtol=1e-4)
    assert (
        model.sample(obs, noise=noise + 0.5, num_steps=2, compiled=True).actions - eager
    ).abs().max() > 1e-2
    with pytest.raises(ValueError, match="compiled=True"):
        model.sample(obs, noise=noise, compiled=True, fast=False)
    # The server's flag reaches the sampler (spied on, not compiled again for a new model).
    calls = []
    monkeypatch.setattr(sampler, "compiled_euler", lambda: calls.append(1) or sampler.euler)
    policy = _load_policy(ServeArgs(config="tiny", random_init=True, compile=True))
    policy.num_steps = 2
    policy.infer(bench_frame(fake_batch(model.config, 1, 8, 7, touching=True)))
    assert calls == [1]
