"""A few minutes on one GPU: TacVLA at pi0.5's full size (`pi05`) in bf16.

    python benchmarks/gpu_check.py --json results/bench/gpu_check_pi05.json       # on an H100
    python benchmarks/gpu_check.py --reduced --device cpu --json /tmp/gpu_check.json  # a CPU try

Stages, each written to the JSON as soon as it finishes (a later failure keeps them):
1. build `pi05` with random weights in fp32 on the device (no checkpoint is read: latency and
   throughput do not depend on the weights' values), its adaRMS layers randomized so that the
   actions depend on the whole prefix; a bf16 copy for inference;
2. `agreement`: bf16 vs fp32 actions from the same observation and noise. Tolerance: the
   relative RMS error of the normalized chunk <= `--tolerance` (default 0.05: bf16 keeps 8
   mantissa bits, about 3 significant digits, and the error passes 18 layers and 10 Euler
   steps);
3. `latency`: one chunk (prefix into the KV cache + 10 Euler steps) at batch 1 in bf16,
   the planned sampler vs every step through `predict_velocity`; goal <= 40 ms median;
4. `train`: LoRA (pi0.5's ranks) steps/s at batch 32 under bf16 autocast, fp32 weights, AdamW
   and clipping as `tacvla.train` does; if batch 32 does not fit, micro-batches of 16, 8 or 4
   with gradient accumulation (the JSON says which);
(with `--compile`, between 3 and 4) `compiled`: the planned sampler with its denoising step
under `torch.compile` (`sample(compiled=True)`), and the time of the first (compiling) call.
The prompt goes through the byte-level ascii tokenizer (the PaliGemma tokenizer needs files
this machine may not have); prompts are then a few dozen tokens longer than PaliGemma's.
"""

from __future__ import annotations

import dataclasses
import platform
import statistics
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import tyro

from tacvla.model.build import build_policy_model
from tacvla.model.configs import get_config
from tacvla.model.expert import AdaRMSNorm
from tacvla.model.fakes import fake_batch, fake_stats
from tacvla.model.lora import apply_lora, count_parameters
from tacvla.model.policy import TacVLAPolicyModel
from tacvla.model.tokenizer import make_tokenizer
from tacvla.provenance import write_result_json

STATE_DIM, ACTION_DIM = 8, 7
LATENCY_GOAL_MS = 40.0


@dataclasses.dataclass(frozen=True)
class Args:
    config: str = "pi05"
    reduced: bool = False  # the config's reduced-width copy (a CPU try of the script)
    device: str = "cuda"
    repeats: int = 20
    warmup: int = 3
    train_steps: int = 5
    batch_size: int = 32
    tolerance: float = 0.05
    compile: bool = False
    json: Path | None = None


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _times(fn: Callable[[], Any], device: torch.device, repeats: int, warmup: int) -> dict:
    for _ in range(warmup):
        fn()
    wall = []
    for _ in range(repeats):
        _sync(device)
        start = time.perf_counter()
        fn()
        _sync(device)
        wall.append((time.perf_counter() - start) * 1000)
    p90 = float(np.percentile(wall, 90))
    return {"min": min(wall), "median": statistics.median(wall), "p90": p90, "n": repeats}


def _randomize_adarms(model: torch.nn.Module, seed: int = 1) -> None:
    """adaRMS layers start at zero (closed residual gates): the expert would then ignore the
    prefix, and a precision check would see only the action projections."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, AdaRMSNorm):
                for param, std in ((module.dense.weight, 0.02), (module.dense.bias, 0.5)):
                    param.copy_(torch.randn(param.shape, generator=generator) * std)


def _inference_copy(model: TacVLAPolicyModel, dtype: torch.dtype) -> TacVLAPolicyModel:
    """A copy in `dtype` whose normalization statistics stay float32."""
    with torch.device(model.device):  # built in place: a CPU init of 3 B weights takes minutes
        copy = build_policy_model(model.config, fake_stats(STATE_DIM, ACTION_DIM))
    copy.load_state_dict(model.state_dict())
    copy.to(dtype)
    for name, module in copy.named_modules():
        if name.endswith("_normalizer"):
            module.float()
    copy._tokenizer = model._tokenizer
    return copy.eval()


class Report:
    def __init__(self, args: Args, config_name: str, device: torch.device) -> None:
        self.args = args
        self.results: dict[str, Any] = {
            "config": config_name,
            "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
            "machine": platform.processor() or platform.machine(),
            "torch": torch.__version__,
            "cuda": torch.version.cuda,
            "tokenizer": "ascii (stand-in for PaliGemma's)",
            "weights": "random (no checkpoint read); adaRMS randomized",
            "errors": {},
        }

    def stage(self, name: str, fn: Callable[[], Any]) -> Any:
        start = time.perf_counter()
        try:
            value = fn()
        except Exception as error:  # a stage's failure is a result; later stages still run
            self.results["errors"][name] = f"{type(error).__name__}: {error}"
            traceback.print_exc()
            value = None
        else:
            self.results[name] = value
        self.results.setdefault("stage_seconds", {})[name] = time.perf_counter() - start
        print(f"[{name}] {time.perf_counter() - start:.1f} s: {value if name != 'build' else ''}")
        if self.args.json is not None:
            write_result_json(self.args.json, self.results)
        return value


def main(args: Args) -> dict[str, Any]:
    device = torch.device(args.device)
    config = get_config(args.config)
    config = config.reduced() if args.reduced else config
    report = Report(args, config.name, device)
    torch.backends.cuda.matmul.allow_tf32 = False  # fp32 means fp32 in the agreement check

    def build() -> dict[str, Any]:
        torch.manual_seed(0)
        with torch.device(device):
            model = build_policy_model(config, fake_stats(STATE_DIM, ACTION_DIM))
        model._tokenizer = make_tokenizer("ascii")
        _randomize_adarms(model)
        report.fp32 = model.eval()
        report.bf16 = _inference_copy(model, torch.bfloat16)
        batch = fake_batch(config, 1, STATE_DIM, ACTION_DIM, image_size=224, touching=True)
        report.observation = model.make_observation(batch)
        total = sum(p.numel() for p in model.parameters())
        return {
            "parameters": total,
            "prefix_tokens": int(model.embed_prefix(report.observation).tokens.shape[1]),
        }

    report.stage("build", build)
    if not hasattr(report, "fp32"):
        return report.results
    obs, horizon = report.observation, config.action_horizon
    noise = torch.randn(
        1, horizon, config.max_action_dim, generator=torch.Generator().manual_seed(2)
    )
    noise = noise.to(device)

    def agreement() -> dict[str, Any]:
        with torch.no_grad():
            full = report.fp32.sample(obs, noise=noise).actions.float()
            half = report.bf16.sample(obs, noise=noise).actions.float()
        error = (half - full).pow(2).mean().sqrt() / full.pow(2).mean().sqrt()
        return {
            "relative_rms_error": float(error),
            "max_abs_difference": float((half - full).abs().max()),
            "tolerance": f"relative RMS <= {args.tolerance}",
            "verdict": "met" if float(error) <= args.tolerance else "missed",
        }

    report.stage("agreement", agreement)

    def latency() -> dict[str, Any]:
        model = report.bf16
        planned = _times(lambda: model.sample(obs, noise=noise), device, args.repeats, args.warmup)
        stepwise = _times(
            lambda: model.sample(obs, noise=noise, fast=False), device, args.repeats, args.warmup
        )
        return {
            "planned_ms": planned,
            "stepwise_ms": stepwise,
            "goal": f"median <= {LATENCY_GOAL_MS} ms",
            "verdict": "met" if planned["median"] <= LATENCY_GOAL_MS else "missed",
        }

    report.stage("latency", latency)

    def compiled() -> dict[str, Any]:
        def chunk() -> Any:
            return report.bf16.sample(obs, noise=noise, compiled=True)

        start = time.perf_counter()
        chunk()
        first = time.perf_counter() - start
        planned = _times(chunk, device, args.repeats, 2)
        return {"first_call_s": first, "planned_compiled_ms": planned}

    if args.compile:
        report.stage("compiled", compiled)
    del report.bf16
    if device.type == "cuda":
        torch.cuda.empty_cache()

    def train_step(model: torch.nn.Module, optimizer: Any, micro: int) -> Callable[[], None]:
        batch = fake_batch(config, micro, STATE_DIM, ACTION_DIM, image_size=224)
        batch = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        params = [p for p in model.parameters() if p.requires_grad]

        def step() -> None:
            optimizer.zero_grad(set_to_none=True)
            for _ in range(args.batch_size // micro):  # gradient accumulation up to the batch
                with torch.autocast(
                    device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"
                ):
                    loss = model.compute_loss(batch)  # type: ignore[operator]
                loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            optimizer.step()

        return step

    def train() -> dict[str, Any]:
        model = apply_lora(report.fp32).train()
        trainable, frozen = count_parameters(model)
        params = [p for p in model.parameters() if p.requires_grad]
        optimizer = torch.optim.AdamW(params, lr=2.5e-5, betas=(0.9, 0.95))
        for micro in (m for m in (args.batch_size, 16, 8, 4) if args.batch_size % m == 0):
            try:
                times = _times(train_step(model, optimizer, micro), device, args.train_steps, 1)
            except torch.OutOfMemoryError:
                optimizer.zero_grad(set_to_none=True)
                torch.cuda.empty_cache()
                continue
            cuda = device.type == "cuda"
            return {
                "batch_size": args.batch_size,
                "micro_batch": micro,
                "steps_per_s": 1000 / times["median"],
                "step_ms": times,
                "trainable_parameters": trainable,
                "frozen_parameters": frozen,
                "peak_memory_gib": torch.cuda.max_memory_allocated(device) / 2**30
                if cuda
                else None,
                "autocast_bf16": cuda,
            }
        raise RuntimeError("no micro-batch down to 4 fit in memory")

    report.stage("train", train)
    return report.results


if __name__ == "__main__":
    main(tyro.cli(Args))
