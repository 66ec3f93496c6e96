"""The one training loop every method shares.

AdamW with warm-up + cosine decay, gradient clipping, optional EMA, bf16 autocast where the
hardware has it, atomic checkpoints and an exact resume: data order is a deterministic
function of (seed, epoch) and every RNG is restored, so on the CPU the losses after a resume
match an uninterrupted run bit for bit.
"""

from __future__ import annotations

import copy
import json
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler
from tqdm import tqdm

from tacvla.checkpoint import load_checkpoint, recover_interrupted_save
from tacvla.methods import Method, exported_position_steps, get_method, load_exported
from tacvla.threads import ThreadLimits, limit_process_threads
from tacvla.train.config import TrainConfig, learning_rate
from tacvla.train.distributed import (
    DistContext,
    barrier,
    gather_objects,
    init_distributed,
    shutdown,
    wrap_for_training,
)
from tacvla.train.metrics import MetricsLog, plot_loss_curve
from tacvla.train.state import (
    TrainerState,
    WeightEMA,
    capture_rng,
    load_training_checkpoint,
    save_training_checkpoint,
)

CHECKPOINT_DIR = "checkpoints/last"
POLICY_DIR = "policy"  # the exported model `tacvla eval` and `tacvla serve` read
# With an EMA of the weights, `POLICY_DIR` holds the average and this folder the same run's
# raw final weights: the two are rolled out side by side, paired by training run.
RAW_POLICY_DIR = "policy_raw"
METRICS_FILE = "metrics.jsonl"
STATS_FILE = "stats.json"


@dataclass(frozen=True)
class TrainResult:
    """Where a run ended. `policy_dir` is None when it stopped early (`stop_after`)."""

    output_dir: Path
    step: int
    last_loss: float
    policy_dir: Path | None


def train(
    config: TrainConfig,
    dataset: Dataset,
    collate_fn: Callable[[list[Any]], Mapping[str, Any]],
    stats: Mapping[str, Any],
    method: Method | None = None,
    position_steps: str = "target",
) -> TrainResult:
    """Train `config.method` on `dataset` (samples shaped by the method's `DataSpec`).

    `stats` are the normalization statistics the model is built with; they are stored with
    the checkpoint (and a resumed run reads them back from there). `position_steps`: where
    the demonstrations' position actions start, recorded with every exported policy so
    that it is evaluated stepping as they did."""
    method = method or get_method(config.method)
    context = init_distributed()
    try:
        return _run(config, method, dataset, collate_fn, dict(stats), context, position_steps)
    finally:
        shutdown(context)


def _run(
    config: TrainConfig,
    method: Method,
    dataset: Dataset,
    collate_fn: Callable[[list[Any]], Mapping[str, Any]],
    stats: dict[str, Any],
    context: DistContext,
    position_steps: str,
) -> TrainResult:
    output = Path(config.output_dir)
    checkpoint = output / CHECKPOINT_DIR
    # A kill between save_checkpoint's two renames parks the last checkpoint aside: undo it.
    resuming = config.resume and recover_interrupted_save(checkpoint)
    stats = _run_stats(output, stats, resuming, context)
    if config.batch_size % context.world_size:
        raise ValueError(
            f"batch_size {config.batch_size} must divide evenly over {context.world_size} workers"
        )

    torch.manual_seed(config.seed)  # the same initial weights on every worker and every run
    model = _build(config, method, stats).to(context.device)
    trainable = [p for p in model.parameters() if p.requires_grad]
    optimizer, peak_lr = _optimizer(config, method, trainable)
    ema = _ema(config, method, model)
    # Each worker draws its own flow-matching / diffusion noise.
    torch.manual_seed(config.seed + 1 + context.rank)
    np.random.seed(config.seed + context.rank)
    state = TrainerState()
    if resuming:
        state = load_training_checkpoint(
            checkpoint, model, optimizer, ema, context.rank, context.world_size
        )
    metrics = MetricsLog(output / METRICS_FILE, state.step) if context.is_main else None

    wrapped = wrap_for_training(model, context)
    use_bf16 = _use_bf16(config, context)
    local_batch = config.batch_size // context.world_size
    sampler, batches_per_epoch = _sampler(dataset, config, context, local_batch)
    run_config = {"method": method.name, "train": asdict(config)}
    last_step = config.steps if config.stop_after is None else min(config.steps, config.stop_after)
    bar = tqdm(
        total=config.steps,
        initial=state.step,
        desc=f"train {method.name}",
        disable=not context.is_main,
        dynamic_ncols=True,
    )
    loss_value = float("nan")
    tick = time.perf_counter()
    while state.step < last_step:
        sampler.set_epoch(state.epoch)
        order = list(sampler)[state.batch_in_epoch * local_batch : batches_per_epoch * local_batch]
        for batch in _epoch_loader(dataset, order, collate_fn, config, state.epoch, local_batch):
            lr = learning_rate(
                state.step, peak_lr, config.warmup_steps, config.steps, config.min_lr_ratio
            )
            for group in optimizer.param_groups:
                group["lr"] = lr
            batch = _to_device(batch, context.device)
            with torch.autocast(context.device.type, dtype=torch.bfloat16, enabled=use_bf16):
                loss = wrapped(batch)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"loss is {loss.item()} at step {state.step}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(trainable, config.grad_clip)
            optimizer.step()
            if ema is not None:
                ema.update(model)
            state.step += 1
            state.batch_in_epoch += 1
            loss_value = loss.item()
            now = time.perf_counter()
            samples_per_s = config.batch_size / max(now - tick, 1e-9)
            tick = now
            bar.update(1)
            bar.set_postfix(loss=f"{loss_value:.4f}", samples_s=f"{samples_per_s:.1f}")
            if metrics is not None and (
                state.step % config.log_every == 0 or state.step == last_step
            ):
                metrics.write(
                    {
                        "step": state.step,
                        "epoch": state.epoch,
                        "loss": loss_value,
                        "lr": lr,
                        "grad_norm": float(grad_norm),
                        "samples_per_s": samples_per_s,
                    }
                )
            if state.step % config.save_every == 0 or state.step == last_step:
                _save(checkpoint, model, run_config, optimizer, ema, state, context)
            snapshot = config.export_every and state.step % config.export_every == 0
            if snapshot and state.step < config.steps and context.is_main:
                snapshot_out = output / snapshot_dir(state.step)
                _export(copy.deepcopy(model), ema, config, method, snapshot_out, position_steps)
            if state.step >= last_step:
                break
            tick = time.perf_counter()  # samples/s counts data + compute, not logging or saving
        else:
            state.epoch += 1
            state.batch_in_epoch = 0
    bar.close()

    policy_dir = None
    if state.step >= config.steps:
        policy_dir = output / POLICY_DIR
        if context.is_main:
            if ema is not None:  # the raw weights first (a LoRA export merges in place)
                raw = copy.deepcopy(model) if config.lora else model
                _export(raw, None, config, method, output / RAW_POLICY_DIR, position_steps)
            _export(model, ema, config, method, policy_dir, position_steps)
            plot_loss_curve(output / METRICS_FILE, output / "loss_curve.png", method.name)
        barrier(context)
    return TrainResult(output, state.step, loss_value, policy_dir)


def _run_stats(
    output: Path, stats: dict[str, Any], resuming: bool, context: DistContext
) -> dict[str, Any]:
    # Models get the statistics as plain JSON values (lists), the form they are stored in,
    # so a fresh run and a resumed one (which reads them back) build identical models.
    if resuming:
        return json.loads((output / STATS_FILE).read_text())
    stats = _jsonable(stats)
    if context.is_main:
        output.mkdir(parents=True, exist_ok=True)
        (output / STATS_FILE).write_text(json.dumps(stats))
    return stats


def _optimizer(
    config: TrainConfig, method: Method, trainable: list[torch.nn.Parameter]
) -> tuple[torch.optim.AdamW, float]:
    # (AdamW, its peak learning rate): the run's settings, else the method's published ones.
    defaults = method.optimizer
    peak_lr = config.lr if config.lr is not None else defaults.lr
    optimizer = torch.optim.AdamW(
        trainable,
        lr=peak_lr,
        betas=config.betas or defaults.betas,
        weight_decay=defaults.weight_decay if config.weight_decay is None else config.weight_decay,
    )
    return optimizer, peak_lr


def _ema(config: TrainConfig, method: Method, model: torch.nn.Module) -> WeightEMA | None:
    defaults = method.optimizer
    decay = defaults.ema_decay if config.ema_decay is None else config.ema_decay
    return WeightEMA(model, decay, defaults.ema_power) if decay else None


def _sampler(
    dataset: Dataset, config: TrainConfig, context: DistContext, local_batch: int
) -> tuple[DistributedSampler[int], int]:
    # (this worker's shuffling sampler, full batches per epoch)
    sampler: DistributedSampler[int] = DistributedSampler(
        dataset,
        num_replicas=context.world_size,
        rank=context.rank,
        shuffle=True,
        seed=config.seed,
        drop_last=True,
    )
    batches_per_epoch = len(sampler) // local_batch
    if batches_per_epoch == 0:
        raise ValueError(
            f"dataset has {len(sampler) * context.world_size} usable samples, "
            f"fewer than one batch of {config.batch_size}"
        )
    return sampler, batches_per_epoch


def _epoch_loader(
    dataset: Dataset,
    order: list[int],
    collate_fn: Callable[[list[Any]], Mapping[str, Any]],
    config: TrainConfig,
    epoch: int,
    local_batch: int,
) -> DataLoader:
    # The rest of an epoch's batches, in `order` (from the sampler, resumed mid-epoch).
    return DataLoader(
        dataset,
        batch_size=local_batch,
        sampler=order,
        collate_fn=collate_fn,
        num_workers=config.num_workers,
        # Each loading worker single-threaded (torch, numpy's BLAS, video decoding): the
        # workers share the cores with the training process (`tacvla.threads`).
        worker_init_fn=_limit_loader_threads if config.num_workers > 0 else None,
        drop_last=True,
        # A private generator: creating a loader must not draw from the global RNG,
        # or a resumed run (new loader mid-epoch) would shift every later noise sample.
        generator=torch.Generator().manual_seed(config.seed + epoch),
    )


def _limit_loader_threads(worker_id: int) -> None:
    limit_process_threads(ThreadLimits(torch=1, blas=1, render=0))


def snapshot_dir(step: int) -> str:
    """The folder of the policy exported at `step` by `TrainConfig.export_every`."""
    return f"{POLICY_DIR}_step{step:06d}"


def _export(
    model: Any,
    ema: WeightEMA | None,
    config: TrainConfig,
    method: Method,
    out: Path,
    position_steps: str,
) -> None:
    # Changes `model` in place: pass a copy for a snapshot taken while training goes on.
    if ema is not None:
        ema.copy_to(model)  # the checkpoint keeps the raw weights; export the average
    if config.lora:
        from tacvla.model.lora import merge_lora

        merge_lora(model)  # the export loads into a plain model, adapters folded in
    method.export(model, out, position_steps)


def export_raw_weights(output: str | Path) -> Path:
    """Export a finished full fine-tune's raw final weights (its last checkpoint's) as
    `RAW_POLICY_DIR`, beside the EMA in `POLICY_DIR`: what the train loop writes itself at
    the end of a run with an EMA, for runs that finished before it did."""
    output = Path(output)
    method, model = load_exported(output / POLICY_DIR)
    raw, config = load_checkpoint(output / CHECKPOINT_DIR)
    if config["train"]["lora"]:
        raise ValueError(f"{output}: a LoRA run's checkpoint holds unmerged adapters")
    if not isinstance(model, torch.nn.Module):
        raise TypeError(f"{output}: method {method.name!r} exports no torch module")
    model.load_state_dict(raw)  # strict: the checkpoint's model is the exported one
    steps = exported_position_steps(output / POLICY_DIR) or "target"
    return method.export(model, output / RAW_POLICY_DIR, steps)


def _build(config: TrainConfig, method: Method, stats: Mapping[str, Any]) -> Any:
    if (config.lora or config.pretrained) and not method.supports_lora:
        raise ValueError(f"--lora and --pretrained apply to the TacVLA family, not {method.name!r}")
    model: Any = method.build_model(stats, config.model_config, config.parsed_overrides())
    if config.pretrained:
        from tacvla.model.weights import load_pi05_weights

        load_pi05_weights(model, config.pretrained)
    if config.lora:
        from tacvla.model.lora import apply_lora

        model = apply_lora(model)
    if not isinstance(model, torch.nn.Module):
        raise TypeError(f"method {method.name!r} built a {type(model).__name__}, not a Module")
    return model


def _save(
    directory: Path,
    model: torch.nn.Module,
    run_config: dict[str, Any],
    optimizer: torch.optim.Optimizer,
    ema: WeightEMA | None,
    state: TrainerState,
    context: DistContext,
) -> None:
    rng_per_rank = gather_objects(capture_rng(), context)
    if context.is_main:
        save_training_checkpoint(directory, model, run_config, optimizer, ema, rng_per_rank, state)
    barrier(context)


def _use_bf16(config: TrainConfig, context: DistContext) -> bool:
    if config.precision == "fp32":
        return False
    on_gpu = context.device.type == "cuda" and torch.cuda.is_bf16_supported()
    if config.precision == "bf16" and not on_gpu:
        raise ValueError("--precision bf16 needs a GPU with bf16 support; use auto or fp32")
    return on_gpu


def _to_device(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    return {
        k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v
        for k, v in batch.items()
    }


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, torch.Tensor | np.ndarray | np.generic):
        return value.tolist()
    if isinstance(value, Sequence) and not isinstance(value, str):
        return [_jsonable(v) for v in value]
    return value
