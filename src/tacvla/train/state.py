"""Everything a resumed run needs to continue bit for bit, as safetensors + JSON.

A training checkpoint (`tacvla.checkpoint` folder) holds:
    model.safetensors      the raw (non-EMA) weights
    config.json            the TrainConfig and the method's model config
    optimizer.safetensors  AdamW moments and step counts, keyed `<param index>.<name>`
    optimizer.json         AdamW param groups (lr, betas, ...)
    ema.safetensors        the EMA shadow weights, when EMA is on
    rng.safetensors        torch (per distributed rank) and numpy generator states
    trainer.json           step, epoch, batch position in the epoch, EMA update count,
                           python RNG state
Data order is a function of (seed, epoch), so (epoch, batch position) restores it.
"""

from __future__ import annotations

import random
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tacvla.checkpoint import load_checkpoint, load_extra_json, load_extra_tensors, save_checkpoint


@dataclass
class TrainerState:
    """Where the loop is: `step` updates done, inside `epoch` after `batch_in_epoch` batches."""

    step: int = 0
    epoch: int = 0
    batch_in_epoch: int = 0


class WeightEMA:
    """Exponential moving average of the trainable weights.

    With `power` None the decay is fixed. With a `power` it warms up as Diffusion Policy's
    `EMAModel` does (inv_gamma 1): decay = min(decay, 1 - (1 + updates) ** -power), so the
    first, far-from-trained weights are soon forgotten and `decay` is the cap it reaches.
    `updates` counts the updates done; a checkpoint keeps it (`save_training_checkpoint`)."""

    def __init__(self, model: torch.nn.Module, decay: float, power: float | None = None):
        self.decay, self.power = decay, power
        self.updates = 0
        self.shadow = {
            name: p.detach().clone() for name, p in model.named_parameters() if p.requires_grad
        }

    def current_decay(self) -> float:
        """The decay the next `update` applies."""
        if self.power is None:
            return self.decay
        return min(self.decay, 1.0 - (1.0 + self.updates) ** -self.power)

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        weight = 1.0 - self.current_decay()
        for name, p in model.named_parameters():
            if name in self.shadow:
                self.shadow[name].lerp_(p.detach(), weight)
        self.updates += 1

    @torch.no_grad()
    def copy_to(self, model: torch.nn.Module) -> None:
        for name, p in model.named_parameters():
            if name in self.shadow:
                p.copy_(self.shadow[name])


def optimizer_to_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], list]:
    """(per-parameter state tensors, param groups as JSON) from `optimizer.state_dict()`."""
    state_dict = optimizer.state_dict()
    tensors = {}
    for index, entries in state_dict["state"].items():
        for name, value in entries.items():
            tensors[f"{index}.{name}"] = torch.as_tensor(value)
    return tensors, state_dict["param_groups"]


def optimizer_from_tensors(tensors: dict[str, torch.Tensor], groups: list) -> dict[str, Any]:
    """The inverse of `optimizer_to_tensors`: a dict for `optimizer.load_state_dict`."""
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        index, name = key.split(".", 1)
        state.setdefault(int(index), {})[name] = value
    return {"state": state, "param_groups": groups}


def capture_rng() -> dict[str, Any]:
    """This process's torch, numpy and python generator states."""
    name, keys, position, has_gauss, gauss = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state() if torch.cuda.is_available() else None,
        "numpy_keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
        "numpy_rest": [name, int(position), int(has_gauss), float(gauss)],
        "python": _to_json(random.getstate()),
    }


def restore_rng(rng: dict[str, Any]) -> None:
    """Put back the states `capture_rng` returned."""
    torch.set_rng_state(rng["torch"])
    if rng.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state(rng["cuda"])
    name, position, has_gauss, gauss = rng["numpy_rest"]
    keys = rng["numpy_keys"].numpy().astype(np.uint32)
    np.random.set_state((name, keys, position, has_gauss, gauss))
    random.setstate(_from_json(rng["python"]))


def save_training_checkpoint(
    directory: Path,
    model: torch.nn.Module,
    config: dict[str, Any],
    optimizer: torch.optim.Optimizer,
    ema: WeightEMA | None,
    rng_per_rank: list[dict[str, Any]],
    state: TrainerState,
) -> Path:
    """Write one atomic training checkpoint (see the module docstring for the layout)."""
    optimizer_tensors, groups = optimizer_to_tensors(optimizer)
    rng_tensors: dict[str, torch.Tensor] = {"numpy_keys": rng_per_rank[0]["numpy_keys"]}
    for rank, rng in enumerate(rng_per_rank):
        rng_tensors[f"torch.{rank}"] = rng["torch"]
        if rng["cuda"] is not None:
            rng_tensors[f"cuda.{rank}"] = rng["cuda"]
    extra_tensors = {"optimizer": optimizer_tensors, "rng": rng_tensors}
    if ema is not None:
        extra_tensors["ema"] = ema.shadow
    trainer = {
        **asdict(state),
        "ema_updates": ema.updates if ema is not None else 0,
        "world_size": len(rng_per_rank),
        "numpy_rest": rng_per_rank[0]["numpy_rest"],
        "python_rng": rng_per_rank[0]["python"],
    }
    return save_checkpoint(
        directory,
        model.state_dict(),
        config,
        extra_tensors=extra_tensors,
        extra_json={"optimizer": groups, "trainer": trainer},
    )


def load_training_checkpoint(
    directory: Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    ema: WeightEMA | None,
    rank: int,
    world_size: int,
) -> TrainerState:
    """Restore model, optimizer, EMA and this rank's RNG from `directory`; returns the
    position to continue from."""
    weights, _ = load_checkpoint(directory)
    model.load_state_dict(weights)
    trainer = load_extra_json(directory, "trainer")
    if trainer["world_size"] != world_size:
        raise ValueError(
            f"checkpoint {str(directory)!r} was written by {trainer['world_size']} workers, "
            f"this run has {world_size}: resume with the same world size"
        )
    optimizer.load_state_dict(
        optimizer_from_tensors(
            load_extra_tensors(directory, "optimizer"), load_extra_json(directory, "optimizer")
        )
    )
    if ema is not None:
        ema.shadow = load_extra_tensors(directory, "ema")
        # Checkpoints from before the count was kept updated the EMA once per step.
        ema.updates = trainer.get("ema_updates", trainer["step"])
    rng = load_extra_tensors(directory, "rng")
    restore_rng(
        {
            "torch": rng[f"torch.{rank}"],
            "cuda": rng.get(f"cuda.{rank}"),
            "numpy_keys": rng["numpy_keys"],
            "numpy_rest": trainer["numpy_rest"],
            "python": trainer["python_rng"],
        }
    )
    return TrainerState(trainer["step"], trainer["epoch"], trainer["batch_in_epoch"])


def _to_json(value: Any) -> Any:
    return [_to_json(v) for v in value] if isinstance(value, tuple | list) else value


def _from_json(value: Any) -> Any:
    return tuple(_from_json(v) for v in value) if isinstance(value, list) else value
