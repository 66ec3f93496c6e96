"""Every named config builds (at reduced width) with the right shapes and pi05_base names."""

from __future__ import annotations

import pytest
import torch

from tacvla.model import CONFIGS, build_policy_model, get_config
from tacvla.model.fakes import fake_stats

LANG = "paligemma_with_expert.paligemma.model.language_model.layers.0"
EXPERT = "paligemma_with_expert.gemma_expert.model"


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_config_builds_reduced_with_shapes(name, make_model, make_batch):
    model = make_model(name)
    config = model.config
    obs = model.make_observation(make_batch(model, 2))
    prefix = model.embed_prefix(obs)
    images = len(config.cameras) * config.vision.tokens_per_image
    assert prefix.tokens.shape[0] == 2 and prefix.tokens.shape[2] == config.language.width
    assert prefix.tokens.shape[1] == images + int(obs.prompt_mask.sum(1).max()) + 36
    actions = model.sample(obs, num_steps=2).actions
    assert actions.shape == (2, config.action_horizon, model.action_dim)
    loss = model.compute_loss(make_batch(model, 2))
    assert loss.ndim == 0 and torch.isfinite(loss)


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_parameter_names_follow_pi05_base(name):
    model = build_policy_model(get_config(name).reduced(), fake_stats())
    names = set(model.state_dict())
    for proj in ("q_proj", "k_proj", "v_proj", "o_proj"):
        assert f"{LANG}.self_attn.{proj}.weight" in names
        assert f"{EXPERT}.layers.0.self_attn.{proj}.weight" in names
    for proj in ("gate_proj", "up_proj", "down_proj"):
        assert f"{LANG}.mlp.{proj}.weight" in names
    assert f"{LANG}.input_layernorm.weight" in names
    assert f"{EXPERT}.layers.0.input_layernorm.dense.weight" in names
    assert f"{EXPERT}.layers.0.post_attention_layernorm.dense.bias" in names
    assert f"{EXPERT}.norm.dense.weight" in names
    assert f"{EXPERT}.layers.0.input_layernorm.weight" not in names  # adaRMS has no scale
    prefix = "paligemma_with_expert.paligemma.model"
    assert f"{prefix}.multi_modal_projector.linear.weight" in names
    if get_config(name).vision.encoder == "siglip":
        assert f"{prefix}.vision_tower.vision_model.embeddings.patch_embedding.weight" in names
    else:  # the frozen pretrained CNN, under the package's own names
        assert f"{prefix}.vision_tower.cnn._conv_stem.weight" in names
    assert f"{prefix}.language_model.embed_tokens.weight" in names
    for head in ("action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out"):
        assert f"{head}.weight" in names
    assert any(n.startswith("tactile_encoder.") for n in names)
    gemma3 = get_config(name).language.family == "gemma3"
    assert (f"{LANG}.self_attn.q_norm.weight" in names) == gemma3
    assert (f"{LANG}.pre_feedforward_layernorm.weight" in names) == gemma3


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_lora_and_fully_trained_prefixes_name_real_modules(name):
    config = get_config(name)
    model = build_policy_model(config.reduced(), fake_stats())
    modules = dict(model.named_modules())
    for prefix, (rank, projections) in config.lora_target_modules.items():
        assert prefix in modules and rank in (16, 32)
        wrapped = [n for n in modules if n.startswith(prefix) and n.split(".")[-1] in projections]
        assert len(wrapped) == 7 * config.reduced().language.depth
    for prefix in config.fully_trained_modules:
        assert prefix in modules, prefix
    # A module starts either pretrained (adapted) or from scratch (fully trained), never both.
    assert not set(config.lora_target_modules) & set(config.fully_trained_modules)


def test_tactile_mode_none_has_no_tactile_tokens(make_model, make_batch):
    model = make_model(tactile_mode="none")
    assert not any(n.startswith("tactile_encoder") for n in model.state_dict())
    obs = model.make_observation(make_batch(model, 2))
    images = len(model.config.cameras) * model.config.vision.tokens_per_image
    assert model.embed_prefix(obs).tokens.shape[1] == images + int(obs.prompt_mask.sum(1).max())


def test_mismatched_expert_is_refused():
    config = get_config("tiny")
    with pytest.raises(ValueError, match="shares attention"):
        config.replace(expert=config.expert.__class__(64, 3, 128, 4, 1, 32))


def test_overrides_reach_nested_fields():
    model = build_policy_model(
        get_config("tiny").reduced(), fake_stats(), **{"tactile.contact_threshold": 42.0}
    )
    assert model.contact_detector.rule.threshold == 42.0
    with pytest.raises(ValueError, match="no field 'nope'"):
        build_policy_model("tiny", fake_stats(), nope=1)


def test_gemma3_rope_bases_alternate():
    thetas = get_config("gemma3-270m").language.layer_rope_thetas()
    assert thetas[5] == 1_000_000.0 and thetas[0] == 10_000.0 and len(thetas) == 18


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pi05", "gemma3-270m"])
def test_full_size_parameter_count_on_meta_device(name):
    with torch.device("meta"):
        model = build_policy_model(name, fake_stats())
    count = sum(p.numel() for p in model.parameters())
    # pi0.5 is about 3.3 B parameters (SigLIP 0.4 B + Gemma 2B + expert 0.3 B + embeddings).
    low, high = {"pi05": (3.0e9, 3.7e9), "gemma3-270m": (0.3e9, 0.6e9)}[name]
    assert low < count < high, count


def test_overrides_that_must_agree_change_together():
    from tacvla.model.build import apply_overrides

    both = {"language.num_kv_heads": 4, "expert.num_kv_heads": 4, "expert.width": 96}
    config = apply_overrides(get_config("tiny"), both)
    assert (config.language.num_kv_heads, config.expert.num_kv_heads) == (4, 4)
    assert config.expert.width == 96 and config.language.width == 128
    with pytest.raises(ValueError, match="num_kv_heads"):
        apply_overrides(get_config("tiny"), {"expert.num_kv_heads": 4})
