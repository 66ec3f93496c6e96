"""The action expert: a Gemma transformer whose every RMSNorm is time-conditioned (adaRMS).

pi0.5 (openpi: gemma.RMSNorm with `cond`): each norm owns a zero-initialized dense layer that
maps the time embedding to (scale, shift, gate):
    out = rms_norm(x) * (1 + scale) + shift,  and the sub-block's residual is x + y * gate.
The final norm is adaptive too. Zero init makes every norm start as a plain RMSNorm with a
closed residual gate, the state pi0.5 fine-tuning starts from.

Key layout: `paligemma_with_expert.gemma_expert.model.layers.N.{self_attn, mlp}.*` as in
Gemma, with `input_layernorm.dense`, `post_attention_layernorm.dense` and `norm.dense`
(`{weight, bias}`) for the adaptive norms.
"""

from __future__ import annotations

import math

import torch
from einops import rearrange
from torch import nn
from transformers.models.gemma.modeling_gemma import GemmaDecoderLayer

from tacvla.model.backbone import hf_text_config
from tacvla.model.configs import GemmaConfig


def sincos_time_embedding(
    t: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0
) -> torch.Tensor:
    """(B,) flow time in [0, 1] -> (B, dim) sin-cos embedding (openpi: posemb_sincos)."""
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=t.device)
    period = min_period * (max_period / min_period) ** fraction
    angles = t.double()[:, None] * (2 * math.pi / period)[None]  # (B, dim/2)
    return torch.cat([angles.sin(), angles.cos()], dim=-1).float()


class AdaRMSNorm(nn.Module):
    """(B, T, D) x, (B, C) cond -> (normed (B, T, D), gate (B, 1, D))."""

    def __init__(self, width: int, cond_dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.eps = eps
        self.dense = nn.Linear(cond_dim, 3 * width)
        nn.init.zeros_(self.dense.weight)
        nn.init.zeros_(self.dense.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x32 = x.float()
        normed = x32 * torch.rsqrt(x32.pow(2).mean(-1, keepdim=True) + self.eps)
        scale, shift, gate = rearrange(self.dense(cond), "b (k d) -> k b 1 d", k=3)
        return (normed * (1 + scale) + shift).type_as(x), gate


class ExpertLayer(GemmaDecoderLayer):
    """A Gemma decoder layer with adaRMS norms and gated residuals."""

    def __init__(self, g: GemmaConfig, layer_idx: int) -> None:
        super().__init__(hf_text_config(g), layer_idx)
        # The Gemma norms are replaced by time-conditioned ones under the same names.
        self.input_layernorm = AdaRMSNorm(g.width, g.width, g.rms_norm_eps)  # type: ignore[assignment]
        self.post_attention_layernorm = AdaRMSNorm(g.width, g.width, g.rms_norm_eps)  # type: ignore[assignment]

    def attention_input(
        self, x: torch.Tensor, cond: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if cond is None:
            raise ValueError("the action expert needs the time embedding `cond`, got None")
        return self.input_layernorm(x, cond)

    def attention_output(
        self,
        x: torch.Tensor,
        attended: torch.Tensor,
        gate: torch.Tensor | None,
        cond: torch.Tensor | None,
    ) -> torch.Tensor:
        assert gate is not None and cond is not None  # attention_input produced them
        x = x + self.self_attn.o_proj(attended) * gate
        normed, mlp_gate = self.post_attention_layernorm(x, cond)
        return x + self.mlp(normed) * mlp_gate


class ExpertModel(nn.Module):
    """The expert's layers and adaptive final norm (no token embedding: inputs are actions)."""

    def __init__(self, g: GemmaConfig) -> None:
        super().__init__()
        self.layers = nn.ModuleList([ExpertLayer(g, i) for i in range(g.depth)])
        self.norm = AdaRMSNorm(g.width, g.width, g.rms_norm_eps)


class GemmaExpert(nn.Module):
    """Holds `model` so parameter names read `gemma_expert.model.*` as in pi05_base."""

    def __init__(self, g: GemmaConfig) -> None:
        super().__init__()
        self.model = ExpertModel(g)
