"""Checkpoints as a folder of safetensors plus JSON, written atomically, never pickle.

Layout of a checkpoint directory:
    model.safetensors   every tensor of the model (normalization statistics included)
    config.json         whatever the writer needs to rebuild the model (a dataclass as dict)
    manifest.json       SHA-256 and size of every other file, written last
Further files (optimizer state, metrics) may sit beside them; `save_checkpoint` writes the
whole folder to a temporary sibling and renames it into place, so a crash mid-write leaves
either the old checkpoint or the new one, never half of each. `load_checkpoint` verifies the
manifest, so a file damaged after the write (a flipped byte, a truncated copy) is named
instead of loading wrong weights. Folders written before manifests existed still load, with
one warning.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from tacvla.atomic_files import fsync, write_text_atomic

log = logging.getLogger(__name__)

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
MANIFEST_FILE = "manifest.json"
MANIFEST_FORMAT = "tacvla-manifest-v1"
_REFUSED_SUFFIXES = (".pt", ".pth", ".bin", ".pkl", ".pickle", ".ckpt")
_warned_unverified: set[Path] = set()


class CheckpointError(ValueError):
    """A checkpoint folder that is damaged or not what its reader expects. The message names
    the folder and the file."""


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
    recover_interrupted_save(directory)
    staging = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
    try:
        save_file(_contiguous(tensors), str(staging / WEIGHTS_FILE))
        _write_json(staging / CONFIG_FILE, dict(config))
        for name, group in (extra_tensors or {}).items():
            save_file(_contiguous(group), str(staging / f"{name}.safetensors"))
        for name, value in (extra_json or {}).items():
            _write_json(staging / f"{name}.json", value)
        _write_manifest(staging)
        for path in (*staging.iterdir(), staging):
            fsync(path)
        if directory.exists():
            retired = _retired(directory)
            shutil.rmtree(retired, ignore_errors=True)
            os.replace(directory, retired)
            os.replace(staging, directory)
            shutil.rmtree(retired, ignore_errors=True)
        else:
            os.replace(staging, directory)
        fsync(directory.parent)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return directory


def add_file(directory: str | Path, name: str, text: str) -> Path:
    """Write `name` into an existing checkpoint and refresh its manifest, both atomically
    (e.g. the method tag `Method.export` adds). Returns the file's path."""
    directory = Path(directory)
    path = directory / name
    write_text_atomic(path, text, durable=True)
    if (directory / MANIFEST_FILE).is_file():
        _write_manifest(directory)
    return path


def recover_interrupted_save(directory: str | Path) -> bool:
    """Whether `directory` holds a checkpoint, after undoing what a kill between the two
    renames of `save_checkpoint` left: the previous checkpoint parked as `.NAME.old` and no
    `NAME`. Stale staging folders of killed writes are removed."""
    directory = Path(directory)
    retired = _retired(directory)
    if not directory.exists() and retired.is_dir():
        os.replace(retired, directory)
        log.warning("%s: restored the previous checkpoint after an interrupted save", directory)
    if directory.parent.is_dir():
        for stale in directory.parent.glob(f".{directory.name}.*"):
            if stale != retired and stale.is_dir():
                shutil.rmtree(stale, ignore_errors=True)
    return directory.is_dir()


def verify_checkpoint(directory: str | Path) -> bool:
    """Check every file listed in the manifest against its size and SHA-256; raises
    `CheckpointError` naming the first file that differs or is missing. Returns False (and
    warns once per folder) for a folder written before manifests existed."""
    directory = Path(directory)
    manifest_path = directory / MANIFEST_FILE
    if not manifest_path.is_file():
        if directory not in _warned_unverified:
            _warned_unverified.add(directory)
            log.warning(
                "%s has no %s (written before manifests existed): its files are not verified",
                directory,
                MANIFEST_FILE,
            )
        return False
    manifest = read_json(manifest_path)
    files = manifest.get("files") if isinstance(manifest, dict) else None
    if manifest.get("format") != MANIFEST_FORMAT or not isinstance(files, dict):
        raise CheckpointError(f"{manifest_path}: expected a {MANIFEST_FORMAT} manifest")
    for name, expected in sorted(files.items()):
        path = directory / name
        if not path.is_file():
            raise CheckpointError(f"{path}: listed in {MANIFEST_FILE} but missing")
        size = path.stat().st_size
        if size != expected["bytes"]:
            raise CheckpointError(
                f"{path}: {size} bytes, {MANIFEST_FILE} says {expected['bytes']} "
                "(truncated or changed since the save); restore the checkpoint or train again"
            )
        if _sha256(path) != expected["sha256"]:
            raise CheckpointError(
                f"{path}: SHA-256 differs from {MANIFEST_FILE} (the file is damaged); "
                "restore the checkpoint or train again"
            )
    return True


def load_checkpoint(directory: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read (tensors, config) from a folder written by `save_checkpoint`, after verifying its
    manifest and that every floating-point tensor is finite.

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
    verify_checkpoint(directory)
    tensors = read_tensors(weights)
    for name, tensor in tensors.items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            bad = int((~torch.isfinite(tensor)).sum())
            raise CheckpointError(
                f"{weights}: tensor {name!r} holds {bad} non-finite values of {tensor.numel()}"
            )
    return tensors, read_json(config_path)


def read_tensors(path: Path) -> dict[str, torch.Tensor]:
    """A safetensors file; a damaged one raises `CheckpointError` naming it."""
    try:
        return load_file(str(path))
    except Exception as exc:  # safetensors raises its own error types for a bad header
        raise CheckpointError(f"{path}: not a readable safetensors file ({exc})") from exc


def read_json(path: Path) -> Any:
    """A JSON file; an empty or malformed one raises `CheckpointError` naming it."""
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: not valid JSON ({exc})") from exc


def check_finite_stats(stats: Any, source: str | Path, path: str = "stats") -> None:
    """Raise `CheckpointError` naming the first entry of (nested) normalization statistics
    that is not a finite number: NaN statistics turn every action into NaN."""
    if isinstance(stats, Mapping):
        for key, value in stats.items():
            check_finite_stats(value, source, f"{path}.{key}")
    elif isinstance(stats, list | tuple):
        for index, value in enumerate(stats):
            check_finite_stats(value, source, f"{path}[{index}]")
    elif isinstance(stats, float) and not math.isfinite(stats):
        raise CheckpointError(f"{source}: {path} is {stats}; statistics must be finite")


def load_extra_tensors(directory: str | Path, name: str) -> dict[str, torch.Tensor]:
    """Read `name.safetensors` written through `save_checkpoint(extra_tensors=...)`."""
    return read_tensors(Path(directory) / f"{name}.safetensors")


def load_extra_json(directory: str | Path, name: str) -> Any:
    """Read `name.json` written through `save_checkpoint(extra_json=...)`."""
    return read_json(Path(directory) / f"{name}.json")


def _contiguous(tensors: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    # safetensors refuses shared or non-contiguous storage; clone so tied weights save too.
    return {k: v.detach().contiguous().clone() for k, v in tensors.items()}


def _retired(directory: Path) -> Path:
    return directory.with_name(f".{directory.name}.old")


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as file:
        while chunk := file.read(2**20):
            digest.update(chunk)
    return digest.hexdigest()


def _write_manifest(folder: Path) -> None:
    files = {
        p.name: {"sha256": _sha256(p), "bytes": p.stat().st_size}
        for p in sorted(folder.iterdir())
        if p.is_file() and p.name != MANIFEST_FILE and not p.name.startswith(".")
    }
    write_text_atomic(
        folder / MANIFEST_FILE,
        json.dumps({"format": MANIFEST_FORMAT, "files": files}, indent=2, sort_keys=True),
        durable=True,
    )


def _write_json(path: Path, value: Any) -> None:
    path.write_text(json.dumps(value, indent=2, sort_keys=True))
