"""What one training run is: a method, a named model config with overrides, datasets and the
optimizer schedule. Every field is a command-line flag of `tacvla train` (tyro)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, Literal


@dataclass(frozen=True)
class TrainConfig:
    """One training run. Optimizer fields left at None take the method's published defaults."""

    method: str = "tacvla"
    """Method id from `tacvla.methods` (tacvla, no_gating, no_tactile, diffusion_policy, dp3)."""
    model_config: str | None = None
    """Named model config (e.g. tiny, gemma3-270m, pi05; dp_small); None: the method's default."""
    model_override: tuple[str, ...] = ()
    """Model config overrides as KEY=VALUE (VALUE parsed as JSON when it parses)."""
    datasets: tuple[str, ...] = ()
    """LeRobot v3 dataset roots; several are trained on together with merged statistics."""
    output_dir: str = "outputs/train"
    """Checkpoints, metrics.jsonl, loss_curve.png and the exported `policy/` land here."""
    steps: int = 1000
    batch_size: int = 32
    """Global batch size; each of W distributed workers gets batch_size / W samples."""
    lr: float | None = None
    warmup_steps: int = 100
    min_lr_ratio: float = 0.1
    """The cosine decays to lr * min_lr_ratio at the last step."""
    betas: tuple[float, float] | None = None
    weight_decay: float | None = None
    grad_clip: float = 1.0
    ema_decay: float | None = None
    """EMA of the weights, exported in place of the raw weights; 0 turns a default EMA off.
    For a method whose EMA warms up (the baselines) this is the decay it warms up to."""
    lora: bool = False
    """LoRA fine-tuning (TacVLA family) instead of training every parameter."""
    pretrained: str | None = None
    """pi0.5 weights to start from (TacVLA family), passed to `load_pi05_weights`."""
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    """auto: bf16 autocast on a GPU that supports it, fp32 otherwise."""
    save_every: int = 500
    export_every: int | None = None
    """Also export the policy every this many steps to `policy_step<N>/` (learning curves:
    each snapshot evaluates like the final `policy/`); None: only the final export."""
    log_every: int = 10
    seed: int = 0
    resume: bool = False
    """Continue from `output_dir/checkpoints/last` exactly where it stopped."""
    stop_after: int | None = None
    """Stop after this step as if interrupted (time-boxed runs; the resume tests)."""
    num_workers: int = 0

    def parsed_overrides(self) -> dict[str, Any]:
        """`model_override` as a dict; values are JSON where they parse, strings otherwise."""
        overrides: dict[str, Any] = {}
        for item in self.model_override:
            key, sep, raw = item.partition("=")
            if not sep or not key:
                raise ValueError(f"--model-override expects KEY=VALUE, got {item!r}")
            try:
                overrides[key] = json.loads(raw)
            except json.JSONDecodeError:
                overrides[key] = raw
        return overrides


def learning_rate(step: int, peak: float, warmup_steps: int, total_steps: int, min_ratio: float):
    """Linear warm-up to `peak`, then cosine decay to `peak * min_ratio` at `total_steps`.

    `step` counts from 0 (the rate used for the first update)."""
    if step < warmup_steps:
        return peak * (step + 1) / (warmup_steps + 1)
    span = max(total_steps - warmup_steps, 1)
    progress = min((step - warmup_steps) / span, 1.0)
    cosine = 0.5 * (1.0 + math.cos(math.pi * progress))
    return peak * (min_ratio + (1.0 - min_ratio) * cosine)
