"""Data-parallel training through `torchrun` (one process per GPU, or several CPU processes
on gloo): process-group setup, the DDP wrapper around `compute_loss`, and gathering per-rank
state for checkpoints. A plain `tacvla train` is the world-size-1 case of the same code."""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistContext:
    """This process's place in the job."""

    rank: int
    world_size: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed() -> DistContext:
    """Join the process group `torchrun` describes (RANK, WORLD_SIZE, LOCAL_RANK); a single
    process without those variables runs alone on the first GPU or the CPU."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if torch.cuda.is_available():
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    if world_size > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return DistContext(rank=rank, world_size=world_size, device=device)


class LossModule(torch.nn.Module):
    """Makes `compute_loss` the module's `forward`, which is what DDP hooks to average
    gradients across workers."""

    module: Any  # the PolicyModel

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.module = model

    def forward(self, batch: Mapping[str, Any]) -> torch.Tensor:
        return self.module.compute_loss(batch)


def wrap_for_training(model: torch.nn.Module, context: DistContext) -> torch.nn.Module:
    """`LossModule(model)`, inside DistributedDataParallel when there are several workers."""
    wrapped: torch.nn.Module = LossModule(model)
    if context.world_size > 1:
        device_ids = [context.device.index] if context.device.type == "cuda" else None
        # find_unused_parameters: some parameters legitimately get no gradient in a step
        # (TacVLA's last backbone layer feeds no action; the no-tactile ablation's encoder).
        wrapped = torch.nn.parallel.DistributedDataParallel(
            wrapped, device_ids=device_ids, find_unused_parameters=True
        )
    return wrapped


def gather_objects(value: Any, context: DistContext) -> list[Any]:
    """`value` from every rank, in rank order (on every rank)."""
    if context.world_size == 1:
        return [value]
    gathered: list[Any] = [None] * context.world_size
    dist.all_gather_object(gathered, value)
    return gathered


def barrier(context: DistContext) -> None:
    if context.world_size > 1:
        dist.barrier()


def shutdown(context: DistContext) -> None:
    if context.world_size > 1 and dist.is_initialized():
        dist.destroy_process_group()
