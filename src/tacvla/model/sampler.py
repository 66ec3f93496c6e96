"""Cached Euler sampling with everything the denoising steps share computed once per chunk.

pi0.5 samples a chunk in 10 Euler steps from t = 1 to t = 0: the prefix runs once into a KV
cache and each step runs only the H action tokens against it (openpi: sample_actions). Only
the action tokens' activations change from step to step. Their attention bias and RoPE
tables depend on the prefix alone, and the flow times, their sin-cos embeddings, the time
MLP and every adaRMS norm's (scale, shift, gate) depend on the step index alone, so
`SuffixPlan` computes them once (the time-dependent ones for all steps in one batched call).
Each step writes its action keys and values into buffers that already hold the prefix's,
instead of concatenating them in every layer. The KV-cache fill skips the last backbone
layer's queries, attention and MLP, whose outputs nothing reads. Each expert layer's q / k / v
projections run as one matmul, and so do its MLP's gate and up (`ExpertProjections`): at the
`tiny` size a step is a few dozen small kernels, and each call costs about as much as its
arithmetic.

`denoise` computes what `TacVLAPolicyModel.sample` computes when each step goes through
`predict_velocity` (`fast=False`), to float rounding; tests compare the two.

Precision: the Euler state x stays float32 whatever the weights' dtype; the action tokens
enter the network in the weights' dtype (`compute_dtype`), and the velocity is added in
float32.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, cast

import torch
import torch.nn.functional as F
from torch import nn

from tacvla.model.attention import (
    KVCache,
    apply_rotary,
    mask_to_bias,
    merge_heads,
    rotary_for_heads,
    split_heads,
)
from tacvla.model.expert import AdaRMSNorm, ExpertLayer, sincos_time_embedding

if TYPE_CHECKING:
    from tacvla.model.policy import Prefix, TacVLAPolicyModel

# (1 + scale, shift, gate) of one adaRMS norm at one step, each (B, 1, De)
Modulation = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


def compute_dtype(model: TacVLAPolicyModel) -> torch.dtype:
    """The dtype the action expert computes in (its weights')."""
    return model.action_in_proj.weight.dtype


def flow_times(steps: int) -> list[float]:
    """t of each Euler step, from 1 (noise) down by dt = -1 / steps."""
    dt = -1.0 / steps
    return [1.0 + i * dt for i in range(steps)]


def expert_layers(model: TacVLAPolicyModel) -> list[ExpertLayer]:
    return cast(list[ExpertLayer], list(model.paligemma_with_expert.gemma_expert.model.layers))


def fill_kv_cache(model: TacVLAPolicyModel, prefix: Prefix) -> KVCache:
    """Run the prefix once: per backbone layer (k, v), each (B, KV, P, hd).

    The prefix attends bidirectionally, so every query sees the same keys: the mask is one
    row per sample, (B, 1, P), not the (B, P, P) that `attention_mask` builds. A query that
    is not attendable itself (padding, a closed gate's tactile tokens) then attends to the
    attendable keys instead of to none; no attendable token ever reads its output, so the
    cache's attendable entries are unchanged. With the steps' one-row bias (`SuffixPlan`),
    dropping the dense masks took the cached chunk at pi0.5's token proportions from 84 to
    70 ms (`results/bench/latency_kv_epyc.json`).
    """
    mask = prefix.attendable[:, None, :]  # (B, 1, P): the same keys for every query
    _, _, cache = model.paligemma_with_expert(
        prefix.tokens, None, mask, prefix.positions, key_bias=prefix.key_bias, prefix_output=False
    )
    return cache


def linear(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """`module(x)`; a plain `nn.Linear` is applied directly (its module call costs a fifth
    of a small projection on CPU). LoRA-wrapped projections go through their own forward."""
    if type(module) is nn.Linear:
        return F.linear(x, module.weight, module.bias)
    return module(x)


# Stack a layer's projections only when their weights are this small (elements per group):
# the stack is rebuilt for every chunk, so that no weight update can leave it stale, and the
# copy must cost less than the 3 matmul calls per layer and step it saves. At pi0.5's size
# (~2.6 M elements for q / k / v) the matmuls dominate and the copy would not pay.
STACK_MAX_ELEMENTS = 1 << 18


def _stackable(modules: tuple[nn.Module, ...]) -> bool:
    """Plain bias-free `nn.Linear`s (Gemma's projections) small enough to stack per chunk."""
    return all(type(m) is nn.Linear and m.bias is None for m in modules) and (
        sum(cast(nn.Linear, m).weight.numel() for m in modules) <= STACK_MAX_ELEMENTS
    )


class ExpertProjections:
    """One expert layer's projections for the denoising steps of one chunk.

    When q / k / v and gate / up are plain bias-free `nn.Linear`s with small weights
    (`STACK_MAX_ELEMENTS`), each group runs as one matmul over its weights stacked for this
    chunk. Otherwise (LoRA-wrapped projections, pi0.5's size) each projection is one call.
    """

    def __init__(self, layer: ExpertLayer) -> None:
        attn, mlp = layer.self_attn, layer.mlp
        self.head_dim = attn.head_dim
        self.attention_eps = layer.input_layernorm.eps
        self.mlp_eps = layer.post_attention_layernorm.eps
        self.o_proj, self.down_proj, self.act_fn = attn.o_proj, mlp.down_proj, mlp.act_fn
        self._qkv = (attn.q_proj, attn.k_proj, attn.v_proj)
        self._gate_up = (mlp.gate_proj, mlp.up_proj)
        self._qkv_split = [m.out_features for m in self._qkv]
        # (q / k / v weights, gate / up weights), each stacked along the outputs, or None
        self.stacked: tuple[torch.Tensor, ...] | None = None
        if _stackable(self._qkv) and _stackable(self._gate_up):
            self.stacked = tuple(
                torch.cat([m.weight for m in g]) for g in (self._qkv, self._gate_up)
            )

    def qkv(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, T, De) -> q (B, Hq, T, hd), k and v (B, KV, T, hd), before RoPE."""
        if self.stacked is None:
            q, k, v = (linear(m, x) for m in self._qkv)
        else:
            q, k, v = F.linear(x, self.stacked[0]).split(self._qkv_split, dim=-1)
        return (
            split_heads(q, self.head_dim),
            split_heads(k, self.head_dim),
            split_heads(v, self.head_dim),
        )

    def mlp(self, x: torch.Tensor) -> torch.Tensor:
        """Gemma's gated MLP, down(act(gate(x)) * up(x))."""
        if self.stacked is None:
            gate, up = (linear(m, x) for m in self._gate_up)
        else:
            gate, up = F.linear(x, self.stacked[1]).chunk(2, dim=-1)
        return linear(self.down_proj, self.act_fn(gate) * up)


def modulated_rms_norm(
    x: torch.Tensor, eps: float, scale: torch.Tensor, shift: torch.Tensor
) -> torch.Tensor:
    """adaRMS with precomputed modulation: rms_norm(x) * (1 + scale) + shift, in float32
    like `AdaRMSNorm`; `scale` is already 1 + scale."""
    normed = F.rms_norm(x.float(), (x.shape[-1],), eps=eps)
    return torch.addcmul(shift, normed, scale).type_as(x)


@dataclass(frozen=True)
class SuffixPlan:
    """What every denoising step of one chunk shares (B = batch, H = action tokens,
    C = cached prefix length, De = expert width).

    bias: (B, 1, 1, C + H) additive logits of the keys, the same for every action query (mask
    and graded key bias);
    rope: per layer (cos, signed sin), each (B, 1, H, hd); keys / values: per layer (B, KV, C + H,
    hd), the prefix's cache followed by the current step's action keys and values;
    projections: per expert layer;
    modulation: [step][norm] for the norms in order (each layer's input and post-attention
    norm, then the final norm); state_tokens: (B, 1, De) (`state_input="expert"`) or None.
    """

    times: list[float]
    bias: torch.Tensor
    rope: list[tuple[torch.Tensor, torch.Tensor]]
    keys: list[torch.Tensor]
    values: list[torch.Tensor]
    projections: list[ExpertProjections]
    modulation: list[list[Modulation]]
    state_tokens: torch.Tensor | None

    @classmethod
    def build(
        cls, model: TacVLAPolicyModel, prefix: Prefix, kv_cache: KVCache, steps: int
    ) -> SuffixPlan:
        joint = model.paligemma_with_expert
        dtype = compute_dtype(model)
        horizon = model.config.action_horizon
        # The action tokens open a new causal segment: each sees every attendable prefix
        # token and every action token (what `_suffix_layout` derives from the ar flags).
        keys_valid = F.pad(prefix.attendable, (0, horizon), value=True)  # (B, C + H)
        bias = mask_to_bias(keys_valid[:, None, :], dtype)  # (B, 1, 1, C + H), every query's
        key_bias = prefix.padded_key_bias(horizon)
        if key_bias is not None:
            bias = bias + key_bias[:, None, None, :].to(dtype)
        steps_ = torch.arange(horizon, device=prefix.positions.device)
        positions = prefix.next_position[:, None] + steps_  # (B, H)
        tables = {
            theta: rotary_for_heads(positions, joint.head_dim, theta, dtype)
            for theta in set(joint.rope_thetas)
        }
        keys, values = [], []
        for k, v in kv_cache:  # (B, KV, C, hd) -> room for the H action keys after them
            batch, kv_heads, cached, head_dim = k.shape
            keys.append(k.new_empty(batch, kv_heads, cached + horizon, head_dim))
            values.append(v.new_empty(batch, kv_heads, cached + horizon, head_dim))
            keys[-1][:, :, :cached] = k
            values[-1][:, :, :cached] = v
        times = flow_times(steps)
        state_tokens = None
        if prefix.state is not None:
            assert model.state_proj is not None
            state_tokens = model.state_proj(prefix.state.to(dtype))[:, None]  # (B, 1, De)
        return cls(
            times=times,
            bias=bias,
            rope=[tables[theta] for theta in joint.rope_thetas],
            keys=keys,
            values=values,
            projections=[ExpertProjections(layer) for layer in expert_layers(model)],
            modulation=_modulation(model, times, prefix.tokens.shape[0], dtype),
            state_tokens=state_tokens,
        )


def _modulation(
    model: TacVLAPolicyModel, times: list[float], batch: int, dtype: torch.dtype
) -> list[list[Modulation]]:
    """Every adaRMS norm's (1 + scale, shift, gate) at every step: [step][norm]."""
    steps, device = len(times), model.device
    time = torch.tensor(times, device=device).repeat_interleave(batch)  # (steps * B,)
    embedding = sincos_time_embedding(time, model.config.expert.width).to(dtype)
    cond = F.silu(model.time_mlp_out(F.silu(model.time_mlp_in(embedding))))  # (steps * B, De)
    expert = model.paligemma_with_expert.gemma_expert.model
    norms: list[AdaRMSNorm] = []
    for layer in expert_layers(model):
        norms += [
            cast(AdaRMSNorm, n) for n in (layer.input_layernorm, layer.post_attention_layernorm)
        ]
    norms.append(expert.norm)
    per_norm = []
    for norm in norms:
        params = norm.dense(cond).view(steps, batch, 3, 1, -1)  # AdaRMSNorm's (k d) split
        scale, shift, gate = params.unbind(2)  # (steps, B, 1, De) each
        per_norm.append(
            list(zip((1 + scale).unbind(0), shift.unbind(0), gate.unbind(0), strict=True))
        )
    return [[mods[step] for mods in per_norm] for step in range(steps)]


def _expert_layer(
    h: torch.Tensor,
    attention_mod: Modulation,
    mlp_mod: Modulation,
    plan: SuffixPlan,
    index: int,
) -> torch.Tensor:
    """Expert layer `index` on the (B, H, De) action tokens against the cached prefix: what
    `joint_layer` with only the suffix stream computes."""
    layer = plan.projections[index]
    cos, sin = plan.rope[index]
    keys, values = plan.keys[index], plan.values[index]
    start = keys.shape[2] - h.shape[1]  # the cached prefix length
    scale, shift, gate = attention_mod
    normed = modulated_rms_norm(h, layer.attention_eps, scale, shift)
    # Expert layers are plain Gemma layers (no q/k norms, unlike a Gemma 3 backbone).
    q, k, v = layer.qkv(normed)
    keys[:, :, start:] = apply_rotary(k, cos, sin)
    values[:, :, start:] = v
    attended = F.scaled_dot_product_attention(
        apply_rotary(q, cos, sin), keys, values, attn_mask=plan.bias, enable_gqa=True
    )
    h = torch.addcmul(h, linear(layer.o_proj, merge_heads(attended)), gate)
    scale, shift, gate = mlp_mod
    normed = modulated_rms_norm(h, layer.mlp_eps, scale, shift)
    return torch.addcmul(h, layer.mlp(normed), gate)


def velocity(
    model: TacVLAPolicyModel, plan: SuffixPlan, x: torch.Tensor, mods: list[Modulation]
) -> torch.Tensor:
    """(B, H, A_max) float32 noisy actions at the time of `mods` (one step's modulation,
    `plan.modulation[step]`) -> velocity (B, H, A_max)."""
    expert = model.paligemma_with_expert.gemma_expert.model
    h = linear(model.action_in_proj, x.to(compute_dtype(model)))  # (B, H, De)
    if plan.state_tokens is not None:
        h = h + plan.state_tokens
    for i in range(len(plan.projections)):
        h = _expert_layer(h, mods[2 * i], mods[2 * i + 1], plan, i)
    scale, shift, _ = mods[-1]
    return linear(model.action_out_proj, modulated_rms_norm(h, expert.norm.eps, scale, shift))


@dataclass(frozen=True)
class Inpainting:
    """Prefix-conditioned sampling: the chunk's first K actions are held on the flow path
    to `target`, x_t = t * noise + (1 - t) * target, after every Euler step (hard
    inpainting), so the other actions are denoised against them and the chunk ends with
    exactly `target` in front. A re-planned chunk thereby continues the actions its
    predecessor had planned and not yet run (beyond the paper; the real-time chunking of
    Black et al. 2025 does this for pi0.5 with soft, guided weights instead)."""

    target: torch.Tensor  # (B, K, A_max) float32 normalized actions, K < H
    noise: torch.Tensor  # (B, K, A_max) float32: the same actions' noise at t = 1

    def apply(self, x: torch.Tensor, t: float) -> torch.Tensor:
        """(B, H, A_max) x at time t, its first K actions replaced by the path's."""
        on_path = t * self.noise + (1.0 - t) * self.target
        return torch.cat([on_path, x[:, on_path.shape[1] :]], dim=1)


def euler(
    model: TacVLAPolicyModel,
    plan: SuffixPlan,
    x: torch.Tensor,
    inpainting: Inpainting | None = None,
) -> torch.Tensor:
    """Every Euler step of `plan` from (B, H, A_max) float32 noise at t = 1 to t = 0."""
    steps = len(plan.modulation)
    dt = -1.0 / steps
    for t, mods in zip(flow_times(steps), plan.modulation, strict=True):
        x = x + dt * velocity(model, plan, x, mods).float()
        if inpainting is not None:
            x = inpainting.apply(x, t + dt)
    return x


@functools.cache
def compiled_euler() -> Callable[..., torch.Tensor]:
    """`euler` through `torch.compile` (built on first use; the first chunk of each new model,
    step count or batch size compiles, ~10-20 s on 2 CPU cores, and needs a C++ compiler)."""
    return torch.compile(euler)


@torch.no_grad()
def denoise(
    model: TacVLAPolicyModel,
    prefix: Prefix,
    noise: torch.Tensor,
    steps: int,
    compiled: bool = False,
    inpainting: Inpainting | None = None,
) -> torch.Tensor:
    """(B, H, A_max) noise at t = 1 -> normalized (B, H, A_max) float32 actions at t = 0.
    compiled: run the steps through `compiled_euler` (the same actions to float rounding).
    inpainting: hold the chunk's first actions on their path (`Inpainting`)."""
    plan = SuffixPlan.build(model, prefix, fill_kv_cache(model, prefix), steps)
    return (compiled_euler() if compiled else euler)(model, plan, noise.float(), inpainting)
