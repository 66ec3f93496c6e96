"""Open-loop execution of action chunks, network-independent (eval loop and robot alike).

Same semantics as `openpi_client.action_chunk_broker.ActionChunkBroker`: infer a chunk of H
actions, hand them out one per step, re-infer once `execute_steps` of them have been used.
Ours hands out the contact flag and tactile activity the gate saw with every step, so a
controller or a log can tell contact phases apart, and passes the frames it does not infer
on to `policy.observe` where the policy keeps an observation history (the diffusion
baselines), so that history holds consecutive frames as in training. With
`commit_steps=K` it also sends the next K actions the old chunk planned and did not run
with the observation it re-plans from (`keys.ACTION_PREFIX`), and a TacVLA policy starts
its new chunk with them (prefix-conditioned sampling, `tacvla.model.sampler.Inpainting`;
beyond the paper). With `free_steps=k0` and a pad's `contact_rule` it re-plans after k0
actions of a chunk inferred while the pad felt nothing, and after `execute_steps` of one
inferred in contact: closed-loop reaching, open-loop manipulation (beyond the paper).
With `ensemble=m` each action of a chunk that runs one action (all of them with
`execute_steps=1`, the free-space ones with `free_steps=1`) is ACT's temporal ensemble
(Zhao et al. 2023) of the consecutive one-action chunks, at most H back (or `window`): their
predictions for this step averaged with weights exp(-m * i), i = 0 the oldest chunk, or
with `statistic="median"` their weighted median, dimension by dimension (beyond ACT: a
median keeps one of the predictions where chunks disagree, a re-grasp's open and closed
hand say, where the mean hands out a grip between the two). `ChunkExecution` holds these
options as one value (the evaluation plan's and the benchmark profile's).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, TypedDict

import numpy as np

from tacvla import keys
from tacvla.contact_rule import ContactRule
from tacvla.interface import ChunkPolicy, InferResult, check_finite_actions


class BrokerStep(TypedDict):
    """One control step handed out by `ActionChunkBroker.step`."""

    action: np.ndarray  # (A,) float32, robot units
    contact: bool  # the contact flag of the chunk this action comes from
    tactile_activity: float
    chunk_step: int  # index of this action inside its chunk (0 = freshly inferred)


@dataclass(frozen=True)
class ChunkExecution:
    """How `ActionChunkBroker` runs a policy's chunks; the defaults are openpi's broker with
    the method's own `execute_steps`, the other options are beyond the paper.

    execute_steps: actions run from each chunk before re-planning (None: the method's own,
        the broker's `execute_steps` argument).
    free_steps: actions run from a chunk inferred while the pad's contact rule finds no
        contact on the observation's tactile frame (None: `execute_steps` always). The
        broker reads the pad itself, so the rule applies to every method alike, a policy
        without tactile tokens included.
    ensemble: with `free_steps=1` (or `execute_steps=1`), hand out the temporal ensemble
        of the free-space (or all) chunks with this weight decay m (ACT's default: 0.01;
        0: equal weights) instead of the newest chunk's first action.
    statistic: the ensemble's weighted "mean" (ACT's) or "median".
    window: the ensemble's newest chunks only, at most this many (None: every chunk whose
        plan reaches this step, as many as the chunk has actions: ACT's).
    fresh_dims: action dimensions the ensemble leaves to the newest chunk.
    name: what results and caches call it (the benchmark's `eval_<name>/` folders).
    """

    execute_steps: int | None = None
    free_steps: int | None = None
    ensemble: float | None = None
    statistic: Literal["mean", "median"] = "mean"
    window: int | None = None
    fresh_dims: tuple[int, ...] = ()
    name: str = "chunked"

    def settings(self) -> dict[str, Any]:
        """The options as JSON values, without the name (an evaluation's record)."""
        return {
            "execute_steps": self.execute_steps,
            "free_steps": self.free_steps,
            "ensemble": self.ensemble,
            "statistic": self.statistic,
            "window": self.window,
            "fresh_dims": list(self.fresh_dims),
        }

    def check(self, execute_steps: int, commit_steps: int, contact_rule: object) -> None:
        """Raise ValueError for options that cannot run together."""
        free_steps, ensemble = self.free_steps, self.ensemble
        if free_steps is not None and free_steps < 1:
            raise ValueError(f"free_steps must be >= 1, got {free_steps}")
        if free_steps is not None and contact_rule is None:
            raise ValueError("free_steps needs the pad's contact_rule to tell free space")
        one_action = free_steps == 1 or (free_steps is None and execute_steps == 1)
        if ensemble is not None and (not one_action or commit_steps or ensemble < 0):
            raise ValueError(
                "ensemble needs free_steps=1 (or execute_steps=1), no commit_steps and a "
                f"decay >= 0; got execute_steps={execute_steps}, free_steps={free_steps}, "
                f"commit_steps={commit_steps}, ensemble={ensemble}"
            )
        if self.statistic not in ("mean", "median"):
            raise ValueError(f"statistic must be 'mean' or 'median', got {self.statistic!r}")
        shaped = self.fresh_dims or self.statistic != "mean" or self.window is not None
        if ensemble is None and shaped:
            raise ValueError("fresh_dims, statistic and window shape the ensemble: set ensemble")
        if self.window is not None and self.window < 1:
            raise ValueError(f"window must be >= 1, got {self.window}")


PAPER_EXECUTION = ChunkExecution()


class ActionChunkBroker:
    """Executes `execute_steps` actions of each chunk, then asks `policy` for a new one.

    Args:
        policy: any `ChunkPolicy` (in-process or `RemotePolicy`).
        execute_steps: k, with 1 <= k <= H, unless `execution.execute_steps` sets another;
            checked against each chunk's length.
        commit_steps: K >= 0 unexecuted actions of each chunk sent with the next inference
            as `keys.ACTION_PREFIX` (0: none, openpi's behaviour); k + K <= H, checked
            against each chunk. Only a policy that reads the key (TacVLA's) honours it.
        execution: the actions run per chunk, re-planning in free space and the temporal
            ensemble (`ChunkExecution`).
        contact_rule: the pad's rule; required with `execution.free_steps`.

    A chunk with a NaN or infinite action raises `NonFiniteActionError` before any of its
    actions is handed out.
    """

    def __init__(
        self,
        policy: ChunkPolicy,
        execute_steps: int,
        commit_steps: int = 0,
        execution: ChunkExecution = PAPER_EXECUTION,
        contact_rule: ContactRule | None = None,
    ) -> None:
        if execution.execute_steps is not None:
            execute_steps = execution.execute_steps
        if execute_steps < 1:
            raise ValueError(f"execute_steps must be >= 1, got {execute_steps}")
        if commit_steps < 0:
            raise ValueError(f"commit_steps must be >= 0, got {commit_steps}")
        execution.check(execute_steps, commit_steps, contact_rule)
        self.policy = policy
        self.execute_steps = execute_steps
        self.commit_steps = commit_steps
        self.execution = execution
        self.contact_rule = contact_rule
        self._one_action_chunks: list[np.ndarray] = []  # one per step, oldest first
        self._chunk: InferResult | None = None
        self._next = 0
        self._limit = execute_steps  # actions to run from the current chunk
        self._committed: np.ndarray | None = None  # (K, A) for the next inference

    def step(self, observation: Mapping[str, Any]) -> BrokerStep:
        """The action for this control step; `observation` is inferred on when a new chunk
        is due, and otherwise only goes to `policy.observe`, if the policy has one."""
        if self._chunk is not None and hasattr(self.policy, "observe"):
            self.policy.observe(observation)
        if self._chunk is None:
            limit = self._steps_for(observation)
            if self._committed is not None:
                observation = {**observation, keys.ACTION_PREFIX: self._committed}
            chunk = self.policy.infer(observation)
            actions = check_finite_actions(np.asarray(chunk["actions"]))  # (H, A)
            free_steps = self.execution.free_steps
            needed = max(self.execute_steps, free_steps or 0) + self.commit_steps
            if actions.ndim != 2 or actions.shape[0] < needed:
                steps = "execute_steps" if free_steps is None else "max(execute_steps, free_steps)"
                raise ValueError(
                    f"policy returned {keys.ACTION} chunk of shape {list(actions.shape)}; "
                    f"expected (H, A) with H >= {steps} + commit_steps = {needed}"
                )
            self._chunk, self._next, self._limit = chunk, 0, limit
            ensembled = self.execution.ensemble is not None and limit == 1
            # the one-action chunks of the steps up to this one, at most H (or the window);
            # none otherwise
            window = min(len(actions), self.execution.window or len(actions))
            recent = [*self._one_action_chunks, actions][-window:]
            self._one_action_chunks = recent if ensembled else []
        chunk, index = self._chunk, self._next
        self._next += 1
        if self._next >= self._limit:
            self._chunk = None
            if self.commit_steps:
                planned = np.asarray(chunk["actions"], dtype=np.float32)
                self._committed = planned[self._next : self._next + self.commit_steps]
        action = self._ensembled() if self._one_action_chunks else chunk["actions"][index]
        return {
            "action": np.asarray(action, dtype=np.float32),
            "contact": bool(chunk["contact"]),
            "tactile_activity": float(chunk["tactile_activity"]),
            "chunk_step": index,
        }

    def _ensembled(self) -> np.ndarray:
        """ACT's temporal ensemble of the one-action chunks for this step (float64)."""
        assert self.execution.ensemble is not None  # chunks are kept only with an ensemble
        chunks = self._one_action_chunks  # oldest first
        # the chunk inferred k steps ago predicts this step at its index k
        predictions = np.stack([c[len(chunks) - 1 - i] for i, c in enumerate(chunks)])
        weights = np.exp(-self.execution.ensemble * np.arange(len(chunks)))  # 0: the oldest
        if self.execution.statistic == "median":
            action = _weighted_median(predictions.astype(np.float64), weights)
        else:
            action = weights @ predictions / weights.sum()
        dims = list(self.execution.fresh_dims)
        action[dims] = chunks[-1][0, dims]
        return action

    def _steps_for(self, observation: Mapping[str, Any]) -> int:
        """Actions to run from a chunk inferred on `observation`."""
        if self.execution.free_steps is None:
            return self.execute_steps
        assert self.contact_rule is not None  # checked in __init__
        if keys.TACTILE not in observation:
            raise ValueError(f"free_steps reads the pad: the observation has no {keys.TACTILE}")
        touching = bool(self.contact_rule.contact(np.asarray(observation[keys.TACTILE])))
        return self.execute_steps if touching else self.execution.free_steps

    def reset(self) -> None:
        """Drop the current chunk and reset the policy (call at each episode start)."""
        self.policy.reset()
        self._chunk, self._next, self._committed = None, 0, None
        self._one_action_chunks = []


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Per column of `values` (n, A), the smallest value whose cumulative weight, in
    ascending order of the values, reaches half of the total: (A,), one of the n values."""
    order = np.argsort(values, axis=0, kind="stable")
    cumulative = np.cumsum(weights[order], axis=0)  # (n, A)
    first = np.argmax(cumulative >= cumulative[-1] / 2, axis=0)
    columns = np.arange(values.shape[1])
    return values[order[first, columns], columns]
