"""The vision-language backbone: SigLIP vision tower + linear projector + Gemma (or Gemma 3)
language model, assembled from `transformers` modules under PaliGemma's parameter names.

Key layout (`lerobot/pi05_base` without its leading `model.`):
    paligemma_with_expert.paligemma.model.vision_tower.vision_model.*   (SiglipVisionModel)
    paligemma_with_expert.paligemma.model.multi_modal_projector.linear.{weight,bias}
    paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight
    paligemma_with_expert.paligemma.model.language_model.layers.N.self_attn.{q,k,v,o}_proj.weight
    paligemma_with_expert.paligemma.model.language_model.layers.N.mlp.{gate,up,down}_proj.weight
    paligemma_with_expert.paligemma.model.language_model.layers.N.{input,post_attention}_layernorm.weight
    paligemma_with_expert.paligemma.model.language_model.norm.weight
Gemma 3 layers add self_attn.{q,k}_norm and {pre,post}_feedforward_layernorm.
The language model's final `norm` is kept for that layout, but pi0.5 never reads the prefix
output (only its keys and values), so it is not applied.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
import transformers
from einops import rearrange
from torch import nn
from transformers.models.gemma.modeling_gemma import GemmaDecoderLayer, GemmaRMSNorm
from transformers.models.gemma3.modeling_gemma3 import Gemma3DecoderLayer

from tacvla.model.configs import GemmaConfig, VisionConfig


def hf_text_config(g: GemmaConfig, vocab_size: int = 1) -> Any:
    """The `transformers` config (GemmaConfig or Gemma3TextConfig) of one transformer."""
    common: dict[str, Any] = dict(
        hidden_size=g.width,
        intermediate_size=g.mlp_dim,
        num_hidden_layers=g.depth,
        num_attention_heads=g.num_heads,
        num_key_value_heads=g.num_kv_heads,
        head_dim=g.head_dim,
        vocab_size=vocab_size,
        rms_norm_eps=g.rms_norm_eps,
        # The layers never read token ids; transformers' defaults (bos 2, eos 1) fall outside
        # the action expert's vocabulary of 1 and made it warn on every model built.
        pad_token_id=None,
        bos_token_id=None,
        eos_token_id=None,
    )
    if g.family == "gemma3":
        return transformers.Gemma3TextConfig(
            **common,
            query_pre_attn_scalar=g.head_dim,
            layer_types=[
                "full_attention" if theta == g.global_rope_theta else "sliding_attention"
                for theta in g.layer_rope_thetas()
            ],
        )
    return transformers.GemmaConfig(**common, hidden_act="gelu_pytorch_tanh")


class GemmaJointLayer(GemmaDecoderLayer):
    """A Gemma decoder layer split around its attention, for joint attention."""

    def attention_input(
        self, x: torch.Tensor, cond: torch.Tensor | None
    ) -> tuple[torch.Tensor, None]:
        return self.input_layernorm(x), None

    def attention_output(
        self, x: torch.Tensor, attended: torch.Tensor, gate: None, cond: torch.Tensor | None
    ) -> torch.Tensor:
        x = x + self.self_attn.o_proj(attended)
        return x + self.mlp(self.post_attention_layernorm(x))


class Gemma3JointLayer(Gemma3DecoderLayer):
    """A Gemma 3 decoder layer (sandwich norms around attention and MLP), split the same way."""

    def attention_input(
        self, x: torch.Tensor, cond: torch.Tensor | None
    ) -> tuple[torch.Tensor, None]:
        return self.input_layernorm(x), None

    def attention_output(
        self, x: torch.Tensor, attended: torch.Tensor, gate: None, cond: torch.Tensor | None
    ) -> torch.Tensor:
        x = x + self.post_attention_layernorm(self.self_attn.o_proj(attended))
        return x + self.post_feedforward_layernorm(self.mlp(self.pre_feedforward_layernorm(x)))


class LanguageModel(nn.Module):
    """Token embedding + decoder layers (+ the unused final norm, see module docstring)."""

    def __init__(self, g: GemmaConfig, vocab_size: int) -> None:
        super().__init__()
        config = hf_text_config(g, vocab_size)
        layer_cls = Gemma3JointLayer if g.family == "gemma3" else GemmaJointLayer
        self.embed_tokens = nn.Embedding(vocab_size, g.width)
        # Gemma's initializer (std 0.02): after the sqrt(width) scale, prompt tokens start at
        # the magnitude of image tokens instead of sqrt(width) times larger.
        nn.init.normal_(self.embed_tokens.weight, std=0.02)
        self.layers = nn.ModuleList([layer_cls(config, i) for i in range(g.depth)])
        self.norm = GemmaRMSNorm(g.width, eps=g.rms_norm_eps)
        self.width = g.width

    def embed(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, L) ids -> (B, L, D) embeddings scaled by sqrt(D), as Gemma does."""
        return self.embed_tokens(tokens) * math.sqrt(self.width)


class Projector(nn.Module):
    """PaliGemma's multi-modal projector: one linear map from vision to language width."""

    def __init__(self, vision_width: int, width: int) -> None:
        super().__init__()
        self.linear = nn.Linear(vision_width, width)


class VisionTower(nn.Module):
    """Holds the SigLIP model as `vision_model`, the name pi05_base (saved with transformers
    4.x, where SiglipVisionModel nested its transformer there) uses; transformers 5 flattened
    that level away."""

    def __init__(self, config: transformers.SiglipVisionConfig) -> None:
        super().__init__()
        self.vision_model = transformers.SiglipVisionModel(config)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        """(B, 3, R, R) -> (B, N, Dv) patch tokens after SigLIP's final layer norm."""
        model = self.vision_model
        encoded = model.encoder(inputs_embeds=self.embed_patches(pixels)).last_hidden_state
        return model.post_layernorm(encoded)

    def embed_patches(self, pixels: torch.Tensor) -> torch.Tensor:
        """(B, 3, R, R) -> (B, N, Dv) patch embeddings with their positions, what
        `SiglipVisionEmbeddings` computes (R a multiple of the patch size). Its stride-p
        convolution with a p x p kernel is one matrix product over the flattened patches,
        which costs far less per call than the convolution primitive at small sizes."""
        embeddings = self.vision_model.embeddings
        conv = embeddings.patch_embedding
        p = conv.kernel_size[0]
        patches = rearrange(
            pixels.to(conv.weight.dtype), "b c (h p) (w q) -> b (h w) (c p q)", p=p, q=p
        )  # (B, N, 3 p p), in the conv weight's (c, p, q) order
        tokens = F.linear(patches, conv.weight.flatten(1), conv.bias)  # (B, N, Dv)
        return tokens + embeddings.position_embedding.weight


class FrozenCNNTower(nn.Module):
    """ImageNet-pretrained EfficientNet-Lite0, frozen (its batch norms stay in eval mode), read
    at its stride-16 map, plus a learned position embedding per cell: a stand-in for
    pi0.5's pretrained SigLIP where no SigLIP weights can be had (`VisionConfig.encoder`).
    `features` is what `tacvla.data.features` caches per recorded frame."""

    def __init__(self, vision: VisionConfig) -> None:
        super().__init__()
        from tacvla.model.efficientnet_lite import load_efficientnet_lite0

        self.cnn = load_efficientnet_lite0().requires_grad_(False)
        self.stride = vision.patch_size
        # a module (not a bare parameter), so LoRA's fully-trained prefixes can name it
        self.position_embedding = nn.Embedding(vision.tokens_per_image, vision.width)
        nn.init.normal_(self.position_embedding.weight, std=0.02)

    def train(self, mode: bool = True) -> FrozenCNNTower:
        super().train(mode)
        self.cnn.eval()  # frozen: batch norm keeps the ImageNet running statistics
        return self

    @torch.no_grad()
    def features(self, pixels: torch.Tensor) -> torch.Tensor:
        """(B, 3, R, R) in [-1, 1] -> (B, R/16, R/16, C) channels-last cells."""
        return self.cnn.features(pixels, self.stride).permute(0, 2, 3, 1)

    def from_features(self, cells: torch.Tensor) -> torch.Tensor:
        """(B, h, w, C) cached cells -> (B, h * w, C) tokens with their positions."""
        positions = self.position_embedding.weight  # (h * w, C)
        return cells.flatten(1, 2).to(positions.dtype) + positions

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.from_features(self.features(pixels))


class PaliGemmaModel(nn.Module):
    """Vision tower + projector + language model."""

    def __init__(self, vision: VisionConfig, language: GemmaConfig, vocab_size: int) -> None:
        super().__init__()
        self.vision_tower: nn.Module
        if vision.encoder == "efficientnet_lite0":
            self.vision_tower = FrozenCNNTower(vision)
        else:
            vision_config = transformers.SiglipVisionConfig(
                hidden_size=vision.width,
                intermediate_size=vision.mlp_dim,
                num_hidden_layers=vision.depth,
                num_attention_heads=vision.num_heads,
                image_size=vision.image_size,
                patch_size=vision.patch_size,
                vision_use_head=False,  # PaliGemma reads the patch tokens, not a pooled vector
            )
            self.vision_tower = VisionTower(vision_config)
        self.multi_modal_projector = Projector(vision.width, language.width)
        self.language_model = LanguageModel(language, vocab_size)

    def embed_image(self, pixels: torch.Tensor) -> torch.Tensor:
        """(B, 3, R, R) in [-1, 1] -> (B, N, D) image tokens (not scaled, as in PaliGemma)."""
        patches = self.vision_tower(pixels)  # (B, N, Dv)
        return self.multi_modal_projector.linear(patches)

    def embed_image_features(self, cells: torch.Tensor) -> torch.Tensor:
        """(B, h, w, C) cached frozen-tower cells -> (B, N, D) image tokens, equal to
        `embed_image` of the frame they were computed from."""
        if not isinstance(self.vision_tower, FrozenCNNTower):
            raise ValueError(
                "cached image features need a frozen vision tower (efficientnet_lite0)"
            )
        return self.multi_modal_projector.linear(self.vision_tower.from_features(cells))


class PaliGemma(nn.Module):
    """Holds `model` so parameter names read `paligemma.model.*` as in PaliGemma."""

    def __init__(self, vision: VisionConfig, language: GemmaConfig, vocab_size: int) -> None:
        super().__init__()
        self.model = PaliGemmaModel(vision, language, vocab_size)
