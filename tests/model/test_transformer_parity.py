"""Our split-around-attention layers compute what the `transformers` layers they subclass
compute, so pretrained Gemma / Gemma 3 weights mean the same thing here."""

from __future__ import annotations

import pytest
import torch

from tacvla.model import get_config
from tacvla.model.attention import attention_mask, mask_to_bias, rotary_tables
from tacvla.model.transformer import PaliGemmaWithExpert


@pytest.mark.parametrize("name", ["tiny", "gemma3-270m"])
def test_prefix_pass_matches_hf_layer_forward(name):
    config = get_config(name).reduced()
    torch.manual_seed(0)
    joint = PaliGemmaWithExpert(config).eval()
    layers = joint.paligemma.model.language_model.layers
    with torch.no_grad():  # non-trivial norms, so a misplaced norm would show
        for layer in layers:
            for param in layer.parameters():
                if param.ndim == 1:
                    param.normal_(0.0, 0.3)
    batch, length = 2, 9
    x = torch.randn(batch, length, config.language.width)
    valid = torch.ones(batch, length, dtype=torch.bool)
    valid[1, -3:] = False
    mask = attention_mask(torch.zeros(batch, length, dtype=torch.long), valid)
    positions = torch.arange(length)[None].expand(batch, -1)
    with torch.no_grad():
        ours, _, cache = joint(x, None, mask, positions)
        reference = x
        for layer, theta in zip(layers, config.language.layer_rope_thetas(), strict=True):
            cos, sin = rotary_tables(positions, config.language.head_dim, theta, x.dtype)
            reference = layer(
                reference,
                position_embeddings=(cos, sin),
                attention_mask=mask_to_bias(mask, x.dtype),
            )
    assert ours is not None and len(cache) == config.language.depth
    torch.testing.assert_close(ours, reference, atol=1e-5, rtol=1e-5)
