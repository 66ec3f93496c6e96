"""One evaluation episode: a `ChunkPolicy` behind an `ActionChunkBroker` drives one env from
a fixed seed until success, failure or the time limit."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from tacvla import keys
from tacvla.interface import ChunkPolicy, NonFiniteActionError
from tacvla.serve.broker import PAPER_EXECUTION, ActionChunkBroker, BrokerStep, ChunkExecution


@dataclass(frozen=True)
class EpisodeRecord:
    """One line of `episodes.jsonl`."""

    method: str
    task: str
    condition: str
    seed: int
    success: bool
    steps: int
    first_contact_step: int | None  # first step the pad touches (see `run_episode`)
    gate_open_steps: int  # steps the policy's gate reported contact (0 without a gate)
    wall_s: float
    # Why the episode ended early as a failure, e.g. the model produced non-finite actions;
    # None for an episode that ran to success or its time limit (and for older records).
    failure: str | None = None

    @property
    def cell(self) -> tuple[str, str, str]:
        return self.method, self.task, self.condition


FrameHook = Callable[[Mapping[str, Any], BrokerStep], None]


def run_episode(
    policy: ChunkPolicy,
    env: Any,
    seed: int,
    execute_steps: int,
    prompt: str,
    max_steps: int | None = None,
    on_step: FrameHook | None = None,
    commit_steps: int = 0,
    execution: ChunkExecution = PAPER_EXECUTION,
) -> dict[str, Any]:
    """Roll out one episode from `env.reset(seed=seed)`; returns the record's episode fields
    (seed, success, steps, first_contact_step, gate_open_steps, wall_s, failure).

    Executes `execute_steps` actions of every chunk, then re-plans (from the next
    `commit_steps` planned actions, `ActionChunkBroker`, which also passes the frames
    between re-plans to a policy that keeps an observation history), as `execution` says
    (`ChunkExecution`: re-planning while the env's pad rule finds no contact, the temporal
    ensemble). The first contact
    is the simulator's ground truth (`info["contact_true"]`) where the env reports it, else
    the env's pad rule (`env.contact_rule`) on the tactile frame. `on_step(obs, step)` sees
    every observation with the action chosen for it (rollout videos). A chunk with NaN or inf
    actions ends the episode as a failure, with the reason in `failure`."""
    start = time.perf_counter()
    rule = env.contact_rule if execution.free_steps is not None else None
    broker = ActionChunkBroker(policy, execute_steps, commit_steps, execution, rule)
    broker.reset()
    obs, info = env.reset(seed=seed)
    success, steps, first_contact, gate_open = bool(info.get("success", False)), 0, None, 0
    failure = None
    while not success and (max_steps is None or steps < max_steps):
        observation = {**obs, keys.PROMPT: prompt}
        touching = (
            info["contact_true"]
            if "contact_true" in info
            else bool(env.contact_rule.contact(np.asarray(obs[keys.TACTILE])))
        )
        if first_contact is None and touching:
            first_contact = steps
        try:
            step = broker.step(observation)
        except NonFiniteActionError as exc:  # never sent to the env; the episode fails
            failure = str(exc)
            break
        gate_open += step["contact"]
        if on_step is not None:
            on_step(observation, step)
        obs, _, terminated, truncated, info = env.step(step["action"])
        steps += 1
        success = bool(info.get("success", False))
        if terminated or truncated:
            break
    return {
        "seed": seed,
        "success": success,
        "steps": steps,
        "first_contact_step": first_contact,
        "gate_open_steps": int(gate_open),
        "wall_s": time.perf_counter() - start,
        "failure": failure,
    }
