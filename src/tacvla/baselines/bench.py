"""Training-step and chunk-latency timings of the baselines on random inputs.

    python -m tacvla.baselines.bench --configs dp_small dp3_small --batch-size 32

Prints one table row per config: parameters, seconds per training step (forward, backward,
AdamW) and milliseconds per `DiffusionChunkPolicy.infer` call. Timings are medians.
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass

import torch
import tyro

from tacvla import keys
from tacvla.baselines.chunk_policy import DiffusionChunkPolicy
from tacvla.baselines.diffusion_policy import CONFIGS as DP_CONFIGS
from tacvla.baselines.diffusion_policy import build_diffusion_policy
from tacvla.baselines.dp3 import build_dp3
from tacvla.baselines.policy import DiffusionBaseline


@dataclass(frozen=True)
class BenchArgs:
    configs: tuple[str, ...] = ("dp_small", "dp3_small")
    batch_size: int = 32
    image_size: int = 96
    state_dim: int = 17
    action_dim: int = 7
    steps: int = 10
    threads: int | None = None
    """torch intra-op threads (None: torch's default)."""
    device: str = "cpu"


def _random_batch(model: DiffusionBaseline, args: BenchArgs) -> dict[str, torch.Tensor]:
    prefix = (args.batch_size, model.n_obs_steps)
    batch = {}
    for key, (frame, dtype) in model.frame_spec().items():
        shape = [args.image_size if size is None else size for size in frame]
        if dtype == torch.uint8:
            batch[key] = torch.randint(0, 256, (*prefix, *shape), dtype=torch.uint8)
        else:
            batch[key] = torch.rand(*prefix, *shape)
    batch[keys.ACTION] = torch.rand(args.batch_size, model.horizon, model.action_dim)
    batch[keys.ACTION_IS_PAD] = torch.zeros(args.batch_size, model.horizon, dtype=torch.bool)
    return batch


def _median_seconds(run, repeats: int) -> float:
    run()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> None:
    args = tyro.cli(BenchArgs, args=argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    stats = {
        keys.STATE: {"min": [-1.0] * args.state_dim, "max": [1.0] * args.state_dim},
        keys.ACTION: {"min": [-1.0] * args.action_dim, "max": [1.0] * args.action_dim},
    }
    print(f"| config | params (M) | train step, batch {args.batch_size} (s) | infer (ms) |")
    print("|---|---|---|---|")
    for name in args.configs:
        build = build_diffusion_policy if name in DP_CONFIGS else build_dp3
        model = build(name, stats).to(args.device)
        batch = _random_batch(model, args)
        optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)

        def train_step(model=model, batch=batch, optimizer=optimizer) -> None:
            loss = model.compute_loss(batch)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()

        step = _median_seconds(train_step, args.steps)
        policy = DiffusionChunkPolicy(model)
        frame = {k: v[0, -1].numpy() for k, v in batch.items() if k in model.frame_spec()}
        infer = _median_seconds(lambda policy=policy, frame=frame: policy.infer(frame), 5)
        params = sum(p.numel() for p in model.parameters()) / 1e6
        print(f"| {name} | {params:.2f} | {step:.3f} | {infer * 1000:.0f} |")


if __name__ == "__main__":
    main()
