"""Open-loop action error: how closely a policy reproduces a dataset's actions, frame by frame.

A policy that fails in closed loop either never fit its demonstrations (its open-loop error
on them is high too) or fit them and drifts away from the demonstrated states once its own
actions steer (the error is low). This tells the two apart without a rollout.

For `frames` frames drawn at random (fixed seed) from the datasets (or the sample `rows`
asked for, to score a subset such as one phase of the task), the policy sees the
recorded observation (and its history, for the diffusion baselines) and predicts a chunk; the
first `execute_steps` actions, the ones a rollout would run, are compared with the recorded
ones. Per action dimension the score is the mean squared error divided by the variance of
the recorded actions over the same frames: 0 is a perfect fit, 1 is no better than always
predicting the mean action (1 - R^2). A dimension the data never varies has no score (None).
Samplers are stochastic, so a multimodal demonstration (two ways round an obstacle) scores
above 0 even for a perfect model.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from tacvla import keys
from tacvla.interface import ChunkPolicy, PolicyModel

if TYPE_CHECKING:
    from tacvla.methods import Method

_CONSTANT_VARIANCE = 1e-12  # recorded actions varying less than this have no score


@dataclass(frozen=True)
class OpenLoopFit:
    """The open-loop score of one policy on one set of datasets."""

    datasets: tuple[str, ...]
    frames: int
    execute_steps: int
    relative_mse: tuple[float | None, ...]  # per action dimension; None: constant in the data

    @property
    def mean(self) -> float:
        """The mean relative MSE over the dimensions that have a score."""
        scored = [v for v in self.relative_mse if v is not None]
        return float(np.mean(scored)) if scored else float("nan")


def open_loop_fit(
    policy: ChunkPolicy,
    datasets: str | Path | Sequence[str | Path],
    *,
    n_obs_steps: int,
    action_horizon: int,
    execute_steps: int,
    point_cloud: bool = False,
    environment_state: bool = False,
    cameras: Sequence[str] = keys.CAMERAS,
    frames: int = 64,
    seed: int = 0,
    rows: Sequence[int] | None = None,
    progress: bool = True,
) -> OpenLoopFit:
    """Score `policy` on `frames` random frames of `datasets` (see the module docstring), or
    on exactly the samples `rows` (indices into the datasets' frames, in order) if given.

    `n_obs_steps`, `action_horizon`, `point_cloud`, `environment_state` and `cameras` are
    the policy's data spec (`Method.data_spec`); `execute_steps` how many actions of each
    chunk a rollout runs."""
    from tacvla.data.dataset import ChunkDataset

    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    if not 1 <= execute_steps <= action_horizon:
        raise ValueError(f"execute_steps must be in [1, {action_horizon}], got {execute_steps}")
    roots = [datasets] if isinstance(datasets, str | Path) else list(datasets)
    data = ChunkDataset(
        roots,
        action_horizon,
        n_obs_steps=n_obs_steps,
        include_point_cloud=point_cloud,
        include_environment_state=environment_state,
        cameras=cameras,
    )
    observe = getattr(policy, "observe", None)
    if n_obs_steps > 1 and observe is None:
        raise ValueError(f"n_obs_steps={n_obs_steps} needs a policy with `observe` (a history)")
    if rows is not None and (len(rows) == 0 or not all(0 <= int(r) < len(data) for r in rows)):
        raise ValueError(f"rows must be a non-empty subset of the {len(data)} samples")
    scored = (
        np.asarray(rows, np.int64)
        if rows is not None
        else np.random.default_rng(seed).choice(len(data), min(frames, len(data)), replace=False)
    )
    predicted, recorded = [], []
    for row in tqdm(scored, desc="open-loop fit", disable=not progress, leave=False):
        item = data[int(row)]
        history = [_frame(item, data.observation_keys, t, n_obs_steps) for t in range(n_obs_steps)]
        policy.reset()
        for frame in history[:-1]:
            observe(frame)  # type: ignore[misc]  # not None: checked above
        chunk = np.asarray(policy.infer(history[-1])["actions"])
        target = item[keys.ACTION].numpy()
        keep = ~item[keys.ACTION_IS_PAD].numpy()[:execute_steps]
        predicted.append(chunk[:execute_steps, : target.shape[1]][keep])
        recorded.append(target[:execute_steps][keep])
    pred, true = np.concatenate(predicted), np.concatenate(recorded)
    variance = true.var(axis=0)
    mse = ((pred - true) ** 2).mean(axis=0)
    scores = tuple(
        float(m / v) if v > _CONSTANT_VARIANCE else None for m, v in zip(mse, variance, strict=True)
    )
    return OpenLoopFit(tuple(str(r) for r in roots), len(scored), execute_steps, scores)


def method_open_loop_fit(
    method: Method,
    model: PolicyModel,
    datasets: str | Path | Sequence[str | Path],
    *,
    frames: int = 64,
    execute_steps: int | None = None,
    rows: Sequence[int] | None = None,
) -> OpenLoopFit:
    """`open_loop_fit` of a trained `model` of `method`, with its config's data spec and (by
    default) its config's number of executed actions per chunk; `rows` as there."""
    spec = method.data_spec(model.config)
    return open_loop_fit(
        method.wrap(model),
        datasets,
        n_obs_steps=spec.n_obs_steps,
        action_horizon=spec.action_horizon,
        execute_steps=execute_steps or method.execute_steps(model.config),
        point_cloud=spec.point_cloud,
        environment_state=spec.environment_state,
        cameras=spec.cameras,
        frames=frames,
        rows=rows,
    )


def _frame(item: dict, observation_keys: Sequence[str], t: int, n_obs_steps: int) -> dict:
    # Frame t of a sample's history as one raw observation (no time axis when T = 1).
    frame = {
        key: (item[key][t] if n_obs_steps > 1 else item[key]).numpy() for key in observation_keys
    }
    frame[keys.PROMPT] = item[keys.PROMPT]
    return frame
