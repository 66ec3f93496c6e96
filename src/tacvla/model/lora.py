"""LoRA fine-tuning (pi0.5 recipe) with `peft`, derived from the model config.

`ModelConfig.lora_target_modules` names, per module prefix, the rank (alpha = rank) and the
projections to wrap: rank 16 on the language backbone, rank 32 on the action expert, on
attention q/k/v/o and the MLP gate/up/down, for the transformers that start pretrained.
`ModelConfig.fully_trained_modules` lists what trains fully (the tactile encoder, the action
and time heads, and every part that starts from scratch); every other parameter is frozen.
So `gemma3-270m` adapts its pretrained Gemma 3 backbone and trains its vision tower and
expert fully, and `tiny` (nothing pretrained) refuses LoRA.

One deliberate difference from openpi: in the last backbone layer only k_proj and v_proj are
adapted. pi0.5 reads only the prefix's keys and values there, never the backbone's output, so
adapters on its q_proj, o_proj and MLP would get zero or no gradient: dead trainable weights
that cost optimizer memory and DDP's unused-parameter search.

Adapters are injected in place (`peft.inject_adapter_in_model`), so the model keeps its
class and its parameter names gain only `.base_layer` / `.lora_{A,B}.default` under the
wrapped projections. `merge_lora` folds them back for export: the merged model has exactly
the parameter names of an un-adapted model.
"""

from __future__ import annotations

import re

from torch import nn

from tacvla.model.configs import LANGUAGE_PREFIX, ModelConfig

ADAPTER = "default"


def _pattern(prefix: str, projections: tuple[str, ...]) -> str:
    """Regex for the full names of `projections` modules under `prefix`."""
    return rf"{re.escape(prefix)}\..*\.({'|'.join(map(re.escape, projections))})"


def _unused_by_actions(config: ModelConfig) -> str:
    """Regex for the projections whose output no action depends on (see module docstring)."""
    last = config.language.depth - 1
    return rf"(.*\.)?{re.escape(LANGUAGE_PREFIX)}\.layers\.{last}\.(self_attn\.[qo]_proj|mlp\.\w+)"


def lora_config(config: ModelConfig):  # -> peft.LoraConfig
    """The `peft.LoraConfig` of `config`: one pattern per target prefix with its rank."""
    from peft import LoraConfig

    patterns = {
        _pattern(prefix, projections): rank
        for prefix, (rank, projections) in config.lora_target_modules.items()
    }
    if not patterns:
        raise ValueError(
            f"config {config.name!r}: no transformer starts pretrained (language_pretrained and "
            "expert_pretrained are False), so LoRA would only freeze random weights; train "
            "without --lora"
        )
    return LoraConfig(
        r=max(patterns.values()),
        lora_alpha=max(patterns.values()),
        # peft full-matches a str target; `(.*\.)?` lets the model sit inside a wrapper
        target_modules=rf"(.*\.)?({'|'.join(patterns)})",
        exclude_modules=_unused_by_actions(config),
        rank_pattern=dict(patterns),
        alpha_pattern=dict(patterns),  # alpha = rank, so the LoRA scale alpha / r is 1
        lora_dropout=0.0,
        bias="none",
    )


def apply_lora(model: nn.Module, config: ModelConfig | None = None) -> nn.Module:
    """Inject LoRA adapters into `model` in place, freeze the rest but the fully trained
    modules, print a one-line summary and return `model`.

    `config` defaults to `model.config` (a TacVLAPolicyModel's). Load pretrained weights
    first (`weights.load_pi05_weights`): the wrapped layers are renamed.
    """
    from peft import inject_adapter_in_model

    config = config if config is not None else getattr(model, "config", None)
    if not isinstance(config, ModelConfig):
        raise TypeError(f"apply_lora: expected a ModelConfig (or model.config), got {config!r}")
    if any(".lora_A." in name for name, _ in model.named_parameters()):
        raise ValueError("apply_lora: the model already has LoRA adapters")
    inject_adapter_in_model(lora_config(config), model, adapter_name=ADAPTER)

    trainable = config.fully_trained_modules
    for name, param in model.named_parameters():
        if ".lora_" in name:
            param.requires_grad_(True)
        else:
            param.requires_grad_(_under_any(name, trainable))
    print(parameter_summary(model))
    return model


def _under_any(name: str, prefixes: tuple[str, ...]) -> bool:
    """Whether parameter `name` lies under one of the module `prefixes` (wrappers allowed)."""
    return any(name.startswith(p + ".") or f".{p}." in name for p in prefixes)


def count_parameters(model: nn.Module) -> tuple[int, int]:
    """(trainable, frozen) parameter counts."""
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    frozen = sum(p.numel() for p in model.parameters() if not p.requires_grad)
    return trainable, frozen


def parameter_summary(model: nn.Module) -> str:
    """`trainable 1.23M / 45.6M parameters (2.7%), frozen 44.4M`."""
    trainable, frozen = count_parameters(model)
    total = trainable + frozen
    share = 100.0 * trainable / total if total else 0.0
    return (
        f"trainable {trainable / 1e6:.2f}M / {total / 1e6:.1f}M parameters ({share:.1f}%), "
        f"frozen {frozen / 1e6:.1f}M"
    )


def merge_lora(model: nn.Module) -> nn.Module:
    """Fold every LoRA adapter into its base weight and put the plain layer back, in place.

    The result has the parameter names of an un-adapted model (a checkpoint of it loads into
    a freshly built model) and the same outputs up to float rounding.
    """
    from peft.tuners.lora import LoraLayer

    wrapped = [(name, m) for name, m in model.named_modules() if isinstance(m, LoraLayer)]
    if not wrapped:
        raise ValueError("merge_lora: the model has no LoRA adapters")
    for name, layer in wrapped:
        layer.merge(safe_merge=True)  # raises on a NaN in the merged weight
        parent_name, _, child = name.rpartition(".")
        parent = model.get_submodule(parent_name) if parent_name else model
        setattr(parent, child, layer.get_base_layer())
    return model
