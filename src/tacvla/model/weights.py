"""Pretrained weights into a TacVLA model: `lerobot/pi05_base` and Gemma 3 270M.

Our parameter names mirror LeRobot's pi0.5 layout (see backbone.py, expert.py, policy.py),
so a `pi05_base` key maps to ours by dropping its leading `model.`. Explicit exceptions:

- `paligemma_with_expert.paligemma.lm_head.weight` is tied to the token embedding; it fills
  `...language_model.embed_tokens.weight` when the checkpoint stores only the head;
- `action_time_mlp_{in,out}` (older LeRobot exports) are today's `time_mlp_{in,out}`;
- keys pi0.5 never reads (the expert's `lm_head` / `embed_tokens`, non-adaptive expert norms of
  pi0 checkpoints, pi0's `state_proj`) are `ignored`, not `unexpected`.

The tactile encoder has no counterpart in `pi05_base` and keeps its fresh initialization
(`new_parameters`). Load pretrained weights before `apply_lora`: LoRA renames the wrapped
layers.
"""

from __future__ import annotations

import functools
import json
import math
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from tacvla.model.configs import GATE_PREFIX, LANGUAGE_PREFIX, TACTILE_PREFIX, ModelConfig

PI05_CHECKPOINT_PREFIX = "model."
_LM_HEAD = "paligemma_with_expert.paligemma.lm_head.weight"
_EMBED = f"{LANGUAGE_PREFIX}.embed_tokens.weight"
_RENAMES = (("action_time_mlp_in.", "time_mlp_in."), ("action_time_mlp_out.", "time_mlp_out."))
_IGNORED = re.compile(
    r"^(paligemma_with_expert\.gemma_expert\.(lm_head|model\.embed_tokens)\."
    r"|paligemma_with_expert\.gemma_expert\.model\.(layers\.\d+\.(input|post_attention)_layernorm"
    r"|norm)\.weight$"
    r"|state_proj\.)"
)
GEMMA3_SOURCE = "gemma3-270m"  # `load_pretrained_weights` source: the PyPI GGUF package
SAFETENSORS_INDEX = "model.safetensors.index.json"
SAFETENSORS_SINGLE = "model.safetensors"


@dataclass
class LoadReport:
    """What a pretrained load did. Names are our parameter names unless said otherwise."""

    loaded: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)  # ours, expected but absent
    unexpected: list[str] = field(default_factory=list)  # checkpoint keys with no home
    ignored: list[str] = field(default_factory=list)  # checkpoint keys unused by design
    shape_mismatch: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = field(
        default_factory=list
    )  # (ours, checkpoint shape, model shape); the parameter keeps its value
    new_parameters: list[str] = field(default_factory=list)  # no pretrained counterpart

    @property
    def ok(self) -> bool:
        """Nothing missing, unexpected or mis-shaped."""
        return not (self.missing or self.unexpected or self.shape_mismatch)

    def summary(self, source: str = "checkpoint") -> str:
        """A few lines: counts, then the first names of every problem."""
        lines = [
            f"{source}: loaded {len(self.loaded)} tensors, {len(self.new_parameters)} new "
            f"parameters start fresh, {len(self.ignored)} ignored, {len(self.missing)} missing, "
            f"{len(self.unexpected)} unexpected, {len(self.shape_mismatch)} shape mismatches"
        ]
        for label, names in (
            ("missing", self.missing),
            ("unexpected", self.unexpected),
            ("shape mismatch", [f"{n} {c} vs model {m}" for n, c, m in self.shape_mismatch]),
        ):
            if names:
                more = f" (+{len(names) - 5} more)" if len(names) > 5 else ""
                lines.append(f"  {label}: {', '.join(names[:5])}{more}")
        return "\n".join(lines)


def pi05_key_to_ours(key: str) -> str:
    """A `lerobot/pi05_base` key -> our parameter name (without any wrapper prefix)."""
    name = key.removeprefix(PI05_CHECKPOINT_PREFIX)
    for old, new in _RENAMES:
        if name.startswith(old):
            name = new + name.removeprefix(old)
    return name


def resolve_checkpoint_files(source: str | Path) -> list[Path]:
    """safetensors files of a local folder (single or sharded with an index) or hub repo."""
    folder = Path(source)
    if not folder.exists():
        folder = _download(str(source))
    if folder.is_file():
        return [folder]
    index = folder / SAFETENSORS_INDEX
    if index.is_file():
        weight_map = json.loads(index.read_text())["weight_map"]
        return [folder / name for name in sorted(set(weight_map.values()))]
    if (folder / SAFETENSORS_SINGLE).is_file():
        return [folder / SAFETENSORS_SINGLE]
    found = sorted(p.name for p in folder.iterdir())
    raise FileNotFoundError(
        f"{folder}: expected {SAFETENSORS_SINGLE} or {SAFETENSORS_INDEX} with its shards, "
        f"found {found}"
    )


def _download(repo_id: str) -> Path:
    from huggingface_hub import snapshot_download

    try:
        return Path(snapshot_download(repo_id, allow_patterns=["*.safetensors", "*.json"]))
    except Exception as error:  # offline, gated or unknown: the same advice applies
        raise OSError(
            f"{repo_id!r} is neither a local path nor a downloadable hub repo "
            f"({type(error).__name__}: {error}). Go online (and `hf auth login` for gated "
            "repos) or pass a local folder holding model.safetensors."
        ) from error


def _wrapper_prefix(model: nn.Module) -> str:
    """What precedes `paligemma_with_expert.` in the model's names ('' for TacVLAPolicyModel)."""
    prefixes = {
        name.partition("paligemma_with_expert.")[0]
        for name, _ in model.named_parameters()
        if "paligemma_with_expert." in name
    }
    if len(prefixes) != 1:
        raise ValueError(
            f"expected one `paligemma_with_expert` module in the model, found prefixes {prefixes}"
        )
    if any("lora_" in name for name, _ in model.named_parameters()):
        raise ValueError("load pretrained weights before apply_lora (LoRA renames the layers)")
    return prefixes.pop()


def _copy_tensors(
    model: nn.Module,
    tensors: Iterable[tuple[str, str | None, Callable[[], torch.Tensor]]],
    in_scope: Callable[[str], bool],
) -> LoadReport:
    """Copy (checkpoint key, our name or None = ignore, tensor getter) into `model`.

    Parameters that the checkpoint should provide (`in_scope`) but does not are `missing`;
    the other parameters that received nothing are `new_parameters`.
    """
    report = LoadReport()
    prefix = _wrapper_prefix(model)
    targets = dict(model.state_dict(keep_vars=True))
    with torch.no_grad():
        for key, ours, get in tensors:
            if ours is None:
                report.ignored.append(key)
                continue
            target = targets.get(prefix + ours)
            if target is None:
                report.unexpected.append(key)
                continue
            value = get()
            if value.shape != target.shape:
                report.shape_mismatch.append((ours, tuple(value.shape), tuple(target.shape)))
                continue
            target.copy_(value.to(target.dtype))
            report.loaded.append(ours)
    received = set(report.loaded) | {name for name, _, _ in report.shape_mismatch}
    for name, _ in model.named_parameters():
        ours = name.removeprefix(prefix)
        if ours not in received:
            (report.missing if in_scope(ours) else report.new_parameters).append(ours)
    return report


def _finish(report: LoadReport, source: str, strict: bool) -> LoadReport:
    print(report.summary(source))
    if strict and not report.ok:
        raise ValueError(f"strict load of {source} failed:\n{report.summary(source)}")
    return report


def load_pi05_weights(model: nn.Module, source: str | Path, *, strict: bool = False) -> LoadReport:
    """Load `lerobot/pi05_base`-layout weights into `model` (a TacVLAPolicyModel, or a module
    holding one) and print a summary.

    `source`: a folder with `model.safetensors` (or shards + `model.safetensors.index.json`),
    a single `.safetensors` file, or a hub repo id such as `lerobot/pi05_base` (downloaded
    with `huggingface_hub`). Tensors stream shard by shard, cast to the parameter's dtype.
    Mis-shaped tensors are reported and not loaded. `strict` raises if anything is missing,
    unexpected or mis-shaped; the tactile encoder is always new.
    """
    from safetensors import safe_open

    files = resolve_checkpoint_files(source)
    handles = [safe_open(str(f), framework="pt") for f in files]
    tensors = {
        key: functools.partial(handle.get_tensor, key)
        for handle in handles
        for key in handle.keys()  # noqa: SIM118 (safe_open has no __iter__)
    }
    return load_pi05_tensors(model, tensors, str(source), strict=strict)


def load_pi05_tensors(
    model: nn.Module,
    tensors: Mapping[str, Callable[[], torch.Tensor]],
    source: str = "checkpoint",
    *,
    strict: bool = False,
) -> LoadReport:
    """`load_pi05_weights` on `pi05_base` key -> tensor getter (read lazily, one at a time):
    the mapping from the checkpoint's names to ours, whatever holds the tensors."""
    names = {pi05_key_to_ours(k) for k in tensors}

    def entries() -> Iterable[tuple[str, str | None, Callable[[], torch.Tensor]]]:
        for key, get in tensors.items():
            name = pi05_key_to_ours(key)
            ours: str | None = name
            if name == _LM_HEAD:
                # tied to the embedding: fill it only where the checkpoint lacks it
                ours = _EMBED if _EMBED not in names else None
            elif _IGNORED.match(name):
                ours = None
            yield key, ours, get

    # pi05_base has neither the tactile encoder nor the graded gate's score
    ours_only = (TACTILE_PREFIX, f"{GATE_PREFIX}.")
    report = _copy_tensors(model, entries(), lambda name: not name.startswith(ours_only))
    return _finish(report, source, strict)


def _close(a: float | tuple[float, ...], b: float | tuple[float, ...]) -> bool:
    """Equal up to float32 rounding: GGUF stores eps 1e-6 as 9.99999997e-07."""
    a_items = a if isinstance(a, tuple) else (a,)
    b_items = b if isinstance(b, tuple) else (b,)
    return len(a_items) == len(b_items) and all(
        math.isclose(x, y, rel_tol=1e-6) for x, y in zip(a_items, b_items, strict=True)
    )


def check_gemma3_backbone(hf_config: Any, config: ModelConfig | None) -> None:
    """Raise if the model's language config would run Gemma 3's weights differently (shapes
    alone do not catch a wrong RoPE base, norm epsilon or layer pattern)."""
    if config is None:
        return
    rope = hf_config.rope_parameters
    pretrained = {
        "width": hf_config.hidden_size,
        "depth": hf_config.num_hidden_layers,
        "mlp_dim": hf_config.intermediate_size,
        "num_heads": hf_config.num_attention_heads,
        "num_kv_heads": hf_config.num_key_value_heads,
        "head_dim": hf_config.head_dim,
        "rms_norm_eps": hf_config.rms_norm_eps,
        "layer_rope_thetas": tuple(rope[t]["rope_theta"] for t in hf_config.layer_types),
    }
    g = config.language
    ours = {name: getattr(g, name) for name in pretrained if name != "layer_rope_thetas"}
    ours["layer_rope_thetas"] = g.layer_rope_thetas()
    differ = {k: (ours[k], v) for k, v in pretrained.items() if not _close(ours[k], v)}
    if g.family != "gemma3":
        differ["family"] = (g.family, "gemma3")
    if differ:
        raise ValueError(
            f"config {config.name!r}: language backbone differs from Gemma 3 270M in "
            f"(ours, pretrained) {differ}; use the 'gemma3-270m' config"
        )


def load_gemma3_language_model(
    model: nn.Module,
    state: Mapping[str, torch.Tensor] | None = None,
    *,
    strict: bool = True,
) -> LoadReport:
    """Copy Gemma 3 270M into the language backbone of a `gemma3-270m` model.

    `state` is an HF `Gemma3ForCausalLM` state dict (`model.layers.N...`); by default the
    PyPI GGUF package's weights (`gemma3_gguf.load_gemma3_270m`), checked against
    `model.config.language` (dims, norm epsilon, per-layer RoPE base). Everything outside the
    language model (vision tower, projector, expert, heads, tactile encoder) is reported as
    `new_parameters`. `strict` raises if a language-model tensor is missing or mis-shaped.
    """
    if state is None:
        from tacvla.model.gemma3_gguf import load_gemma3_270m

        hf_config, state, _ = load_gemma3_270m()
        check_gemma3_backbone(hf_config, getattr(model, "config", None))

    def entries() -> Iterable[tuple[str, str | None, Callable[[], torch.Tensor]]]:
        for key in state:
            ours: str | None = key  # no `model.` prefix: reported as unexpected
            if key == "lm_head.weight":
                ours = None  # tied to the embedding
            elif key.startswith("model."):
                ours = f"{LANGUAGE_PREFIX}.{key.removeprefix('model.')}"
            yield key, ours, functools.partial(state.__getitem__, key)

    report = _copy_tensors(model, entries(), lambda name: name.startswith(LANGUAGE_PREFIX))
    return _finish(report, "Gemma 3 270M", strict)


def load_pretrained_weights(
    model: nn.Module, source: str | Path, *, strict: bool = False
) -> LoadReport:
    """What `--pretrained` means: `"gemma3-270m"` loads Gemma 3 270M from the PyPI package
    into the language backbone (`load_gemma3_language_model`, always strict: the package
    holds every language tensor); anything else is a `pi05_base`-layout folder, file or hub
    repo (`load_pi05_weights`)."""
    if str(source) == GEMMA3_SOURCE and not Path(source).exists():
        return load_gemma3_language_model(model, strict=True)
    return load_pi05_weights(model, source, strict=strict)
