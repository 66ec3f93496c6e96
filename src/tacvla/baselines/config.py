"""Configuration pieces shared by the Diffusion Policy and DP3 baselines.

Every config is a frozen dataclass; the method configs (`DiffusionPolicyConfig`,
`DP3Config`) nest these and live in a named registry beside their model.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

from tacvla.config_fields import config_from_dict
from tacvla.contact_rule import VITAC_PAD, ContactRule


@dataclass(frozen=True)
class UnetConfig:
    """`ConditionalUnet1D` sizes. Defaults are Diffusion Policy's and DP3's public ones."""

    down_dims: tuple[int, ...] = (512, 1024, 2048)
    step_embed_dim: int = 128
    kernel_size: int = 5
    groups: int = 8


@dataclass(frozen=True)
class NoiseConfig:
    """The diffusers scheduler used for training and sampling.

    Diffusion Policy: DDPM, 100 train and 100 inference steps, epsilon prediction.
    DP3: DDIM, 100 train and 10 inference steps, sample prediction.

    `objective` other than "diffusion" is a diagnostic only (T3's first rung in
    `results/diagnosis/`): the same U-Net trained by TacVLA's flow matching ("flow":
    pi0.5's time distribution, the step embedding reading t x `train_steps`, and
    `inference_steps` Euler steps from N(0, I)), or as a regressor of the chunk ("regression":
    a zero chunk and step 0 in, the chunk out by MSE). The scheduler then goes unused.
    """

    scheduler: Literal["ddpm", "ddim"] = "ddpm"
    train_steps: int = 100
    inference_steps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: Literal["epsilon", "sample"] = "epsilon"
    clip_sample: bool = True  # the public configs clip the predicted x0 to [-1, 1]
    objective: Literal["diffusion", "flow", "regression"] = "diffusion"
    # "flow": sampling starts from this x N(0, I); 0 is what the benchmark's TacVLA family
    # samples from (`ModelConfig.sampling_noise_scale`). Evaluation can set it.
    sampling_noise_scale: float = 1.0


@dataclass(frozen=True)
class TactileConfig:
    """`TactileEncoder` sizes, identical for both baselines by default."""

    channels: int = 16
    feature_dim: int = 64
    # Normalization range used when the dataset stats have no tactile entry: the sensor's
    # calibrated 0-255 count scale.
    default_range: tuple[float, float] = (0.0, 255.0)
    # The training data's contact rule (`tacvla.contact_rule`), set by training as for
    # TacVLA and under the same names. The baselines have no gate: it only counts the
    # `tactile_activity` they report, and publishes the rule beside their policy.
    contact_threshold: float = VITAC_PAD.threshold
    contact_min_count: int = VITAC_PAD.min_count

    @property
    def contact_rule(self) -> ContactRule:
        return ContactRule(self.contact_threshold, self.contact_min_count)


Config = TypeVar("Config")


def resolve_config(
    registry: Mapping[str, Config], config: str | Config, overrides: Mapping[str, Any]
) -> Config:
    """A registry name or a config instance, with `overrides` applied to its fields; a
    dotted name reaches a nested config (`{"noise.inference_steps": 10}`) and lists become
    tuples (overrides parsed from JSON on the command line)."""
    if isinstance(config, str) and config not in registry:
        raise ValueError(f"unknown config {config!r}; known: {sorted(registry)}")
    resolved = registry[config] if isinstance(config, str) else config
    for name, value in overrides.items():
        resolved = _replace_path(resolved, name.split("."), value, name)
    if overrides:  # checked field by field, as a saved config is (one line naming the field)
        fields = dataclasses.asdict(resolved)  # type: ignore[call-overload]
        resolved = config_from_dict(type(resolved), fields, "override")
    return resolved


def _replace_path(config: Any, path: list[str], value: Any, name: str) -> Any:
    head, rest = path[0], path[1:]
    fields = [f.name for f in dataclasses.fields(config)]
    if head not in fields:
        raise ValueError(f"override {name!r}: {type(config).__name__} has no field {head!r}")
    if rest:
        value = _replace_path(getattr(config, head), rest, value, name)
    elif isinstance(value, list):
        value = tuple(value)
    return dataclasses.replace(config, **{head: value})
