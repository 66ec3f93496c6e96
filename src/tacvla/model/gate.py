"""The contact-aware gate (paper, section III-B), one small unit the policy composes.

The token topology is fixed: the 36 tactile tokens always occupy their prefix slots (so RoPE
positions never move with contact). With contact c = 0 the gate
- zeroes their embeddings, z_tac = c * z_tac (this also removes the positional-embedding
  offset and any pre-contact noise or drift), and
- marks them not attendable, M_tac = c, so no token attends to them and what they compute
  themselves is never read.
Mode "ungated" (the paper's no-gating ablation) keeps the gate open whatever the contact.

Mode "graded" (beyond the paper, whose stated limitation is a binary heuristic) keeps the
binary gate as a hard outer switch and learns how much touch to trust once it is open:

    g = c * sigmoid(w . f + b),   f = contact_features(raw map)   (B,) in [0, 1]
    z_tac = g * z_tac,            attention logit of every key that is a tactile token += log g

- c = 0 is handled exactly as in mode "gated" (tokens zeroed by `where`, keys masked, no bias
  added), so the closed-gate invariance and the token-dropping fast path hold unchanged. The
  learned part can only down-weight touch, never open a closed gate: a trained score cannot
  let pre-contact noise or drift in.
- Scaling the embeddings alone would not be enough: RMSNorm in the first backbone layer
  undoes a global scale of a token, so a small g would barely change what the tactile keys
  contribute. The additive bias log g multiplies the softmax weight every query gives each
  tactile key by g (before renormalization), so g also sets how much the images, prompt and
  actions attend to touch, in every layer. g is floored at `MIN_GATE` there, so it is finite.
- Features are cheap, bounded summaries of the *raw* map (normalizing per frame would
  destroy absolute force): log(1 + taxels above the contact threshold), log(1 + total
  pressure) and the peak, each scaled to [0, 1] with the map clipped to the 0-255 range, so
  any input (a saturated pad, a zero pad with c forced on, a huge value) gives finite g.
- The score is linear in the features: 4 parameters, interpretable, monotone per feature,
  and enough to say "trust a firm grasp more than a brush" or the reverse. It starts at
  w = 0, b = `INITIAL_LOGIT` (g = 0.95 in contact), close to the paper's gate and far enough
  from saturation that the sigmoid still passes gradient.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from tacvla import keys
from tacvla.model.configs import TactileMode

ADC_MAX = 255.0  # the raw map's scale (REFERENCE section 6: 8-bit counts)
NUM_TAXELS = keys.TACTILE_SHAPE[0] * keys.TACTILE_SHAPE[1]
NUM_FEATURES = 3
INITIAL_LOGIT = math.log(0.95 / 0.05)  # g = 0.95 in contact at initialization
MIN_GATE = 1e-4  # floor of g inside the attention bias: log g stays finite (about -9.2)


def contact_features(tactile_raw: torch.Tensor, activity: torch.Tensor) -> torch.Tensor:
    """(B, 15, 8) raw map, (B,) taxels above the contact threshold -> (B, 3) in [0, 1]:
    log(1 + activity), log(1 + total pressure) and the peak, each scaled by its maximum."""
    pressure = tactile_raw.float().clamp(0.0, ADC_MAX).flatten(1)  # (B, 120)
    return torch.stack(
        [
            torch.log1p(activity.float().clamp(0.0, NUM_TAXELS)) / math.log1p(NUM_TAXELS),
            torch.log1p(pressure.sum(-1)) / math.log1p(NUM_TAXELS * ADC_MAX),
            pressure.amax(-1) / ADC_MAX,
        ],
        dim=-1,
    )


@dataclass(frozen=True)
class GateOutput:
    """tokens (B, N, D) gated tactile tokens; attendable (B, N) bool; weight (B,) g in
    [0, 1] (binary modes: 0 or 1); key_bias (B, N) additive attention logits for the
    tactile keys (mode "graded" only, else None)."""

    tokens: torch.Tensor
    attendable: torch.Tensor
    weight: torch.Tensor
    key_bias: torch.Tensor | None


class ContactGate(nn.Module):
    """(B, N, D) tactile tokens, (B,) contact, (B, 15, 8) raw map, (B,) activity -> GateOutput.

    Parameters (mode "graded" only): `score.{weight, bias}`, the linear score of the features.
    """

    def __init__(self, mode: TactileMode) -> None:
        super().__init__()
        if mode not in ("gated", "ungated", "graded"):
            raise ValueError(
                f"ContactGate: mode must be 'gated', 'ungated' or 'graded', got {mode!r}"
            )
        self.mode = mode
        self.score: nn.Linear | None = None
        if mode == "graded":
            self.score = nn.Linear(NUM_FEATURES, 1)
            nn.init.zeros_(self.score.weight)
            nn.init.constant_(self.score.bias, INITIAL_LOGIT)

    def is_open(self, contact: torch.Tensor) -> torch.Tensor:
        """(B,) bool: whether the tactile tokens take part for each sample."""
        return torch.ones_like(contact) if self.mode == "ungated" else contact

    def weight(
        self, contact: torch.Tensor, tactile_raw: torch.Tensor, activity: torch.Tensor
    ) -> torch.Tensor:
        """(B,) float g: 1 / 0 by `is_open` in the binary modes, c * sigmoid(score) if graded."""
        open_ = self.is_open(contact)
        if self.score is None:
            return open_.float()
        features = contact_features(tactile_raw, activity).to(self.score.weight.dtype)
        graded = torch.sigmoid(self.score(features)[:, 0])  # (B,)
        return torch.where(open_, graded, torch.zeros_like(graded))

    def forward(
        self,
        tokens: torch.Tensor,
        contact: torch.Tensor,
        tactile_raw: torch.Tensor,
        activity: torch.Tensor,
    ) -> GateOutput:
        batch, num_tokens, _ = tokens.shape
        open_ = self.is_open(contact)  # (B,)
        weight = self.weight(contact, tactile_raw, activity)  # (B,)
        key_bias = None
        if self.score is not None:
            tokens = tokens * weight[:, None, None].to(tokens.dtype)
            # No bias on a closed gate: there the mask alone acts, exactly as in mode "gated".
            log_gate = torch.log(weight.clamp_min(MIN_GATE))  # (B,) finite
            key_bias = torch.where(open_, log_gate, torch.zeros_like(log_gate))
            key_bias = key_bias[:, None].expand(batch, num_tokens)  # (B, N)
        # where() rather than a product: the closed gate's output is exactly zero.
        gated = torch.where(open_[:, None, None], tokens, torch.zeros_like(tokens))  # (B, N, D)
        return GateOutput(gated, open_[:, None].expand(batch, num_tokens), weight, key_bias)
