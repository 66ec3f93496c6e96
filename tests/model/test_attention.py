"""The ar-mask rule, positions and the joint attention against a plain reference."""

from __future__ import annotations

import torch

from tacvla.model.attention import (
    MASKED_LOGIT,
    attention_mask,
    mask_to_bias,
    positions_from_valid,
)


def test_prefix_bidirectional_suffix_causal_block():
    # 3 prefix tokens (the last one padding), then a 2-token action block (ar = 1, 0).
    ar = torch.tensor([[0, 0, 0, 1, 0]])
    valid = torch.tensor([[True, True, False, True, True]])
    expected = torch.tensor(
        [
            [1, 1, 0, 0, 0],  # prefix sees the valid prefix only, never the actions
            [1, 1, 0, 0, 0],
            [0, 0, 0, 0, 0],  # a padding query sees nothing
            [1, 1, 0, 1, 1],  # actions see the valid prefix and each other
            [1, 1, 0, 1, 1],
        ],
        dtype=torch.bool,
    )
    assert torch.equal(attention_mask(ar, valid)[0], expected)


def test_causal_chain():
    ar = torch.ones(1, 4, dtype=torch.long)
    valid = torch.ones(1, 4, dtype=torch.bool)
    assert torch.equal(attention_mask(ar, valid)[0], torch.ones(4, 4, dtype=torch.bool).tril())


def test_positions_skip_padding():
    valid = torch.tensor([[True, False, True, True, False, True]])
    assert positions_from_valid(valid).tolist() == [[0, 0, 1, 2, 2, 3]]


def test_fully_masked_row_stays_finite():
    q = torch.randn(1, 2, 3, 8)
    mask = torch.tensor([[[False, False, False], [True, True, False], [True, True, True]]])
    out = torch.nn.functional.scaled_dot_product_attention(
        q, q, q, attn_mask=mask_to_bias(mask, q.dtype)
    )
    assert torch.isfinite(out).all()
    assert mask_to_bias(mask, torch.float32)[0, 0, 0, 0] == MASKED_LOGIT
