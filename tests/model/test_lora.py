"""LoRA: which parameters train (counted from the dimensions), frozen ones get no gradient,
merging keeps the outputs, and an adapted model still learns."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from tacvla.model import get_config
from tacvla.model.configs import GemmaConfig, ModelConfig
from tacvla.model.lora import apply_lora, count_parameters, merge_lora
from tacvla.model.weights import load_pi05_weights


def _lora_size(g: GemmaConfig, rank: int, backbone: bool) -> int:
    """LoRA parameters of one transformer: rank * (in + out) per wrapped projection. In the
    backbone's last layer only k/v are wrapped: its output is never read (only its keys and
    values), so q_proj, o_proj and the MLP would get no gradient."""
    q, kv = g.num_heads * g.head_dim, g.num_kv_heads * g.head_dim
    in_out = [
        (g.width, q),  # q_proj
        (g.width, kv),  # k_proj
        (g.width, kv),  # v_proj
        (q, g.width),  # o_proj
        (g.width, g.mlp_dim),  # gate_proj
        (g.width, g.mlp_dim),  # up_proj
        (g.mlp_dim, g.width),  # down_proj
    ]
    per_layer = sum(i + o for i, o in in_out)
    unused = sum(i + o for i, o in (in_out[0], *in_out[3:])) if backbone else 0
    return rank * (g.depth * per_layer - unused)


def _heads_size(c: ModelConfig) -> int:
    """action_in_proj, action_out_proj, time_mlp_in, time_mlp_out (weights + biases)."""
    a, w = c.max_action_dim, c.expert.width
    return (a * w + w) + (w * a + a) + 2 * (w * w + w)


def _expert_size(g: GemmaConfig) -> int:
    """The whole action expert: per layer q/k/v/o and the MLP (no biases) and two adaRMS dense
    layers (width -> 3 * width, with bias); plus the adaptive final norm."""
    q, kv = g.num_heads * g.head_dim, g.num_kv_heads * g.head_dim
    ada_rms = g.width * 3 * g.width + 3 * g.width
    attention = g.width * (q + 2 * kv) + q * g.width
    per_layer = attention + 3 * g.width * g.mlp_dim + 2 * ada_rms
    return g.depth * per_layer + ada_rms


@pytest.mark.parametrize("name", ["pi05", "gemma3-270m"])
def test_trainable_and_frozen_counts_follow_the_dimensions(make_model, name: str) -> None:
    config = get_config(name).reduced()
    model = make_model(config)
    total = sum(p.numel() for p in model.parameters())
    fully_trained = _heads_size(config) + sum(p.numel() for p in model.tactile_encoder.parameters())
    if not config.vision_pretrained:  # gemma3-270m: vision starts from scratch and trains
        backbone = model.paligemma_with_expert.paligemma.model
        fully_trained += sum(p.numel() for p in backbone.vision_tower.parameters())
        fully_trained += sum(p.numel() for p in backbone.multi_modal_projector.parameters())
    lora = _lora_size(config.language, 16, True)
    if config.expert_pretrained:
        lora += _lora_size(config.expert, 32, False)
    else:  # gemma3-270m: the expert starts from scratch, so it trains fully (no adapters)
        fully_trained += _expert_size(config.expert)

    apply_lora(model)
    assert count_parameters(model) == (lora + fully_trained, total - fully_trained)


def test_lora_is_refused_when_nothing_is_pretrained(make_model) -> None:
    model = make_model("tiny")
    with pytest.raises(ValueError, match="no transformer starts pretrained"):
        apply_lora(model)
    assert all(p.requires_grad for p in model.parameters())  # nothing was frozen


def test_frozen_parameters_get_no_gradient(make_model, make_batch) -> None:
    model = apply_lora(make_model("pi05"))
    model.compute_loss(make_batch(model, 2)).backward()
    frozen = [n for n, p in model.named_parameters() if not p.requires_grad]
    trainable = [n for n, p in model.named_parameters() if p.requires_grad]
    assert any(".lora_B." in n for n in trainable) and frozen
    assert all(model.get_parameter(n).grad is None for n in frozen)
    assert all(model.get_parameter(n).grad is not None for n in trainable)
    assert all(".lora_" not in n for n in frozen)
    assert not any("embed_tokens" in n or "base_layer" in n for n in trainable)


def test_merged_model_matches_the_adapted_one(make_model, make_batch) -> None:
    model = make_model("pi05")
    obs = model.make_observation(make_batch(model, 2, touching=True))
    noise = torch.randn(2, model.config.action_horizon, model.config.max_action_dim)
    with torch.no_grad():
        base = model.sample(obs, noise=noise).actions
        apply_lora(model)
        for name, param in model.named_parameters():
            if ".lora_B." in name:  # B starts at zero; make the adapters change the outputs
                param.normal_(0.0, 0.05)
        adapted = model.sample(obs, noise=noise).actions
        assert not torch.allclose(adapted, base, atol=1e-3)
        merge_lora(model)
        merged = model.sample(obs, noise=noise).actions
    torch.testing.assert_close(merged, adapted, atol=1e-5, rtol=1e-4)

    fresh = make_model("pi05", seed=5)
    assert sorted(model.state_dict()) == sorted(fresh.state_dict())
    fresh.load_state_dict(model.state_dict(), strict=True)
    with torch.no_grad():
        torch.testing.assert_close(fresh.sample(obs, noise=noise).actions, merged)


def test_lora_model_still_trains(make_model, make_batch) -> None:
    model = apply_lora(make_model("pi05")).train()
    batch = make_batch(model, 2)
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    losses = []
    for _ in range(8):
        torch.manual_seed(0)  # the same noise and flow times every step: one fixed target
        loss = model.compute_loss(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.7 * losses[0], losses
    lora_b = [p for n, p in model.named_parameters() if ".lora_B." in n]
    assert all(p.abs().sum() > 0 for p in lora_b)  # every adapter learned, not only the heads


def test_pretrained_weights_must_load_before_lora(make_model, tmp_path: Path) -> None:
    save_file({}, str(tmp_path / "model.safetensors"))
    with pytest.raises(ValueError, match="before apply_lora"):
        load_pi05_weights(apply_lora(make_model("pi05")), tmp_path)
    with pytest.raises(ValueError, match="already has LoRA"):
        apply_lora(apply_lora(make_model("pi05")))
