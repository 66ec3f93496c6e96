"""`tacvla train`: fine-tune one method on LeRobot v3 datasets.

    tacvla train --method tacvla --datasets data/tight_shaft --steps 3000 --output-dir out/t1
    torchrun --nproc-per-node 4 -m tacvla.train --method tacvla --datasets ... --lora

The loop lives in `tacvla.train.loop`; this module reads the datasets, computes (or merges)
their normalization statistics and hands both to it.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import tyro

from tacvla.methods import Method, get_method
from tacvla.train.config import TrainConfig
from tacvla.train.loop import TrainResult, train

__all__ = ["TrainConfig", "TrainResult", "load_training_data", "main", "train", "train_on_datasets"]


def load_training_data(
    method: Method,
    roots: Sequence[str],
    action_horizon: int | None = None,
    model_config: str | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> tuple[Any, Any, Any]:
    """(dataset, collate_fn, stats) over `roots`, shaped by the method's data needs (and, for
    a model config with a frozen vision tower, its cached cells in place of images).

    Statistics come from each dataset's `meta/stats.json` (computed where it is missing),
    merged across datasets by frame count (`ChunkDataset.stats`)."""
    if not roots:
        raise ValueError("no --datasets given: pass one or more LeRobot v3 dataset roots")
    from tacvla.data.dataset import ChunkDataset, collate

    spec = method.data
    dataset = ChunkDataset(
        list(roots),
        action_horizon=action_horizon or spec.action_horizon,
        n_obs_steps=spec.n_obs_steps,
        include_point_cloud=spec.point_cloud,
        include_environment_state=spec.environment_state,
        frame_encoder=method.data_frame_encoder(model_config, overrides),
    )
    return dataset, collate, dataset.stats


def train_on_datasets(config: TrainConfig) -> TrainResult:
    """Read `config.datasets` and run the training loop on them."""
    method = get_method(config.method)
    overrides = config.parsed_overrides()
    horizon = overrides.get("action_horizon")  # a changed H changes the data
    dataset, collate_fn, stats = load_training_data(
        method, config.datasets, horizon, config.model_config, overrides
    )
    return train(config, dataset, collate_fn, stats, method)


def main(argv: list[str] | None = None) -> None:
    config = tyro.cli(TrainConfig, args=sys.argv[1:] if argv is None else argv)
    result = train_on_datasets(config)
    if os.environ.get("RANK", "0") != "0":
        return  # under torchrun only the first worker reports
    where = result.policy_dir or f"{result.output_dir} (stopped early; --resume continues)"
    print(f"trained {config.method} for {result.step} steps, last loss {result.last_loss:.4f}")
    print(f"policy: {where}")


if __name__ == "__main__":
    main()
