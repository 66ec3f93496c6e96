"""Checkpoints as a folder of safetensors plus JSON, written atomically, never pickle.

Layout of a checkpoint directory:
    model.safetensors   every tensor of the model (normalization statistics included)
    config.json         whatever the writer needs to rebuild the model (a dataclass as dict)
Further files (optimizer state, metrics) may sit beside them; `save_checkpoint` writes the
whole folder to a temporary sibling and renames it into place, so a crash mid-write leaves
either the old checkpoint or the new one, never half of each.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
_REFUSED_SUFFIXES = (".pt", ".pth", ".bin", ".pkl", ".pickle", ".ckpt")


def save_checkpoint(
    directory: str | Path,
    tensors: Mapping[str, torch.Tensor],
    config: Mapping[str, Any],
    extra_tensors: Mapping[str, Mapping[str, torch.Tensor]] | None = None,
    extra_json: Mapping[str, Any] | None = None,
) -> Path:
    """Write `tensors` and `config` (and optional `name.safetensors` / `name.json` files)
    to `directory`, replacing it atomically. Returns the directory."""
    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
    try:
        save_file(_contiguous(tensors), str(staging / WEIGHTS_FILE))
        (staging / CONFIG_FILE).write_text(json.dumps(dict(config), indent=2, sort_keys=True))
        for name, group in (extra_tensors or {}).items():
            save_file(_contiguous(group), str(staging / f"{name}.safetensors"))
        for name, value in (extra_json or {}).items():
            (staging / f"{name}.json").write_text(json.dumps(value, indent=2, sort_keys=True))
        if directory.exists():
            retired = directory.with_name(f".{directory.name}.old")
            shutil.rmtree(retired, ignore_errors=True)
            os.replace(directory, retired)
            os.replace(staging, directory)
            shutil.rmtree(retired, ignore_errors=True)
        else:
            os.replace(staging, directory)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return directory


def load_checkpoint(directory: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read (tensors, config) from a folder written by `save_checkpoint`.

    Refuses folders that hold pickled weights instead: loading a pickle runs arbitrary code.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"checkpoint directory {str(directory)!r} does not exist")
    weights = directory / WEIGHTS_FILE
    if not weights.is_file():
        pickled = sorted(p.name for p in directory.iterdir() if p.suffix in _REFUSED_SUFFIXES)
        hint = f" (found pickled files {pickled}, which are refused)" if pickled else ""
        raise FileNotFoundError(f"{str(directory)!r} has no {WEIGHTS_FILE}{hint}")
    config_path = directory / CONFIG_FILE
    if not config_path.is_file():
        raise FileNotFoundError(f"{str(directory)!r} has no {CONFIG_FILE}")
    return load_file(str(weights)), json.loads(config_path.read_text())


def load_extra_tensors(directory: str | Path, name: str) -> dict[str, torch.Tensor]:
    """Read `name.safetensors` written through `save_checkpoint(extra_tensors=...)`."""
    return load_file(str(Path(directory) / f"{name}.safetensors"))


def load_extra_json(directory: str | Path, name: str) -> Any:
    """Read `name.json` written through `save_checkpoint(extra_json=...)`."""
    return json.loads((Path(directory) / f"{name}.json").read_text())


def _contiguous(tensors: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    # safetensors refuses shared or non-contiguous storage; clone so tied weights save too.
    return {k: v.detach().contiguous().clone() for k, v in tensors.items()}
