"""The contact-aware gate (paper, section III-B), one small unit the policy composes.

The token topology is fixed: the 36 tactile tokens always occupy their prefix slots (so RoPE
positions never move with contact). With contact c = 0 the gate
- zeroes their embeddings, z_tac = c * z_tac (this also removes the positional-embedding
  offset and any pre-contact noise or drift), and
- marks them not attendable, M_tac = c, so no token attends to them and what they compute
  themselves is never read.
Mode "ungated" (the paper's no-gating ablation) keeps the gate open whatever the contact.
"""

from __future__ import annotations

import torch
from torch import nn

from tacvla.model.configs import TactileMode


class ContactGate(nn.Module):
    """(B, N, D) tactile tokens, (B,) contact -> (gated tokens (B, N, D), attendable (B, N))."""

    def __init__(self, mode: TactileMode) -> None:
        super().__init__()
        if mode not in ("gated", "ungated"):
            raise ValueError(f"ContactGate: mode must be 'gated' or 'ungated', got {mode!r}")
        self.mode = mode

    def is_open(self, contact: torch.Tensor) -> torch.Tensor:
        """(B,) bool: whether the tactile tokens take part for each sample."""
        return contact if self.mode == "gated" else torch.ones_like(contact)

    def forward(
        self, tokens: torch.Tensor, contact: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        batch, num_tokens, _ = tokens.shape
        open_ = self.is_open(contact)  # (B,)
        # where() rather than a product: the closed gate's output is exactly zero.
        gated = torch.where(open_[:, None, None], tokens, torch.zeros_like(tokens))  # (B, N, D)
        return gated, open_[:, None].expand(batch, num_tokens)
