"""`tacvla train`: fine-tune one method on LeRobot v3 datasets.

    tacvla train --method tacvla --datasets data/tight_shaft --steps 3000 --output-dir out/t1
    torchrun --nproc-per-node 4 -m tacvla.train --method tacvla --datasets ... --lora

The loop lives in `tacvla.train.loop`; this module reads the datasets, computes (or merges)
their normalization statistics, sets the model's contact rule from the one the datasets
record, and hands all of it to the loop. The exported policy's config holds that rule.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import sys
from collections.abc import Mapping, Sequence
from typing import Any

import tyro

from tacvla.methods import Method, get_method
from tacvla.train.config import TrainConfig
from tacvla.train.loop import TrainResult, train

__all__ = [
    "TrainConfig",
    "TrainResult",
    "datasets_position_steps",
    "load_training_data",
    "main",
    "train",
    "train_on_datasets",
    "with_datasets_contact_rule",
]

log = logging.getLogger(__name__)


def load_training_data(
    method: Method,
    roots: Sequence[str],
    model_config: str | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> tuple[Any, Any, Any]:
    """(dataset, collate_fn, stats) over `roots`, shaped by the data spec of the model config
    `model_config` with `overrides` (its horizon and history, whatever the config calls
    them), and for a config with a frozen vision tower, its cached cells in place of images.

    Statistics come from each dataset's `meta/stats.json` (computed where it is missing),
    merged across datasets by frame count (`ChunkDataset.stats`)."""
    if not roots:
        raise ValueError("no --datasets given: pass one or more LeRobot v3 dataset roots")
    from tacvla.data.dataset import ChunkDataset, collate

    config = method.model_config(model_config, overrides)
    spec = method.data_spec(config)
    dataset = ChunkDataset(
        list(roots),
        action_horizon=spec.action_horizon,
        n_obs_steps=spec.n_obs_steps,
        include_point_cloud=spec.point_cloud,
        include_environment_state=spec.environment_state,
        cameras=spec.cameras,
        frame_encoder=method.data_frame_encoder(config),
    )
    return dataset, collate, dataset.stats


CONTACT_FIELDS = ("tactile.contact_threshold", "tactile.contact_min_count")


def with_datasets_contact_rule(config: TrainConfig, infos: Mapping[str, Any]) -> TrainConfig:
    """`config` with the contact rule its datasets record (root -> info.json) as model
    overrides, so the model gates as the pad that recorded them.

    The user's own `tactile.contact_*` overrides win. Datasets that record different rules
    are refused; datasets that record none (recorded before the rule was) keep the model
    config's default, with a warning."""
    overrides = config.parsed_overrides()
    if any(name in overrides for name in CONTACT_FIELDS):
        return config
    from tacvla.data.collect import recorded_contact_rule

    rules = {root: recorded_contact_rule(info) for root, info in infos.items()}
    known = {rule for rule in rules.values() if rule is not None}
    if len(known) > 1:
        listed = "; ".join(f"{root}: {rule}" for root, rule in rules.items())
        raise ValueError(
            f"the training datasets record different contact rules ({listed}): train on one "
            f"pad's data, or set the rule with --model-override {CONTACT_FIELDS[0]}=T "
            f"{CONTACT_FIELDS[1]}=N"
        )
    unrecorded = [root for root, rule in rules.items() if rule is None]
    if not known:
        log.warning(
            "%s record no contact rule (recorded before tacvla collect wrote one): the model "
            "config's default applies; re-collect, or set %s and %s",
            ", ".join(unrecorded), *CONTACT_FIELDS,
        )  # fmt: skip
        return config
    (rule,) = known
    if unrecorded:
        log.warning("%s record no contact rule: assuming the others' (%s)", unrecorded, rule)
    recorded = (f"{CONTACT_FIELDS[0]}={rule.threshold}", f"{CONTACT_FIELDS[1]}={rule.min_count}")
    return dataclasses.replace(config, model_override=(*config.model_override, *recorded))


def datasets_position_steps(infos: Mapping[str, Any]) -> str:
    """Where the position actions of datasets (root -> info.json) start; datasets that
    step from different origins are refused: no policy can step as both did."""
    from tacvla.data.collect import recorded_position_steps

    origins = {root: recorded_position_steps(info) for root, info in infos.items()}
    if len(set(origins.values())) > 1:
        listed = "; ".join(f"{root}: from the {origin}" for root, origin in origins.items())
        raise ValueError(
            f"the training datasets' position actions start in different places ({listed}): "
            "train on demonstrations recorded with one --position-steps"
        )
    return next(iter(origins.values()), "target")


def train_on_datasets(config: TrainConfig) -> TrainResult:
    """Read `config.datasets` and run the training loop on them, with the contact rule the
    datasets record (`with_datasets_contact_rule`); the exported policy records where
    their position actions start (`datasets_position_steps`)."""
    method = get_method(config.method)
    dataset, collate_fn, stats = load_training_data(
        method, config.datasets, config.model_config, config.parsed_overrides()
    )
    infos = {str(r): ds.info for r, ds in zip(config.datasets, dataset.datasets, strict=True)}
    position_steps = datasets_position_steps(infos)
    if method.gates_on_contact:
        config = with_datasets_contact_rule(config, infos)
    return train(config, dataset, collate_fn, stats, method, position_steps)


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
