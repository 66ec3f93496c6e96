"""Evaluate one policy over task x condition x seed, resumably and optionally in parallel.

Each (task, condition, seed) is one job. Finished jobs are appended to `episodes.jsonl` as
they complete, and a rerun skips the ones already there, so a killed evaluation continues
per episode. With `workers > 1` jobs run in spawned processes (`worker_pool`, which the
benchmark keeps open across its stages), each with one thread for torch, one for numpy's
BLAS and none for the renderer (`tacvla.threads`: without these limits the pool stalled,
its workers' BLAS threads spinning on each other); a worker opens the policy with the first
job of an evaluation that reaches it. One worker runs in this process, with the same limits.
`default_workers` is one worker per core.

`runs.json` beside the records holds the settings every episode there ran with (how the
chunks were executed, the time limit, the image size, the noise scale) and, per invocation
that ran episodes, the commit, command, date, policy and count: a resumed evaluation with other
settings is refused rather than mixed into the same records.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import multiprocessing
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from multiprocessing.pool import Pool
from pathlib import Path
from typing import Any

from tqdm import tqdm

from tacvla import keys, provenance
from tacvla.atomic_files import write_text_atomic
from tacvla.contact_rule import check_pad_rule, metadata_rule
from tacvla.evaluate.report import append_record, read_records
from tacvla.evaluate.rollout import EpisodeRecord, run_episode
from tacvla.interface import ChunkPolicy
from tacvla.serve.broker import PAPER_EXECUTION, BrokerStep, ChunkExecution
from tacvla.task_facts import TASK_FACTS, TASK_IDS
from tacvla.threads import ThreadLimits, available_cores, child_environment, limit_process_threads

EPISODES_FILE = "episodes.jsonl"
RUNS_FILE = "runs.json"  # the settings of the records beside it and who ran them
# Settings added after runs.json files were written, with what their absence meant.
ADDED_RUN_SETTINGS = {"position_steps": "target"}

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PolicySource:
    """Where the policy comes from: an exported folder (`tacvla train`'s `policy/`) or a
    running `tacvla serve` at `remote` (ws://HOST:PORT)."""

    checkpoint: str | None = None
    remote: str | None = None
    api_key: str | None = None
    # Start the flow from `sampling_noise_scale * N(0, I)` instead of the saved config's
    # scale (`ModelConfig.sampling_noise_scale`); None keeps the trained one.
    sampling_noise_scale: float | None = None

    def position_steps(self) -> str | None:
        """Where the policy's demonstrations' position actions started, as its export
        records; None where it records none (exported before it did, or `remote`)."""
        if self.checkpoint is None:
            return None
        from tacvla.methods import exported_position_steps

        return exported_position_steps(self.checkpoint)

    def open(self) -> tuple[ChunkPolicy, str, int, EnvNeeds]:
        """(policy, method id, default execute steps, what the env must observe)."""
        if (self.checkpoint is None) == (self.remote is None):
            raise ValueError("give exactly one of a policy folder or --remote ws://HOST:PORT")
        if self.remote is not None:
            from tacvla.serve.client import RemotePolicy

            if self.sampling_noise_scale is not None:
                raise ValueError("a --remote policy samples as its server does: no noise scale")

            policy = RemotePolicy(self.remote, api_key=self.api_key)
            meta = policy.metadata
            needs_cloud = any("point_cloud" in key for key in meta.get("observation_spec", {}))
            needs = EnvNeeds(
                point_cloud=needs_cloud,
                environment_state=keys.ENVIRONMENT_STATE in meta.get("observation_spec", {}),
            )
            return policy, "remote", max(1, int(meta["action_horizon"]) // 2), needs
        from tacvla.methods import load_exported

        method, model = load_exported(str(self.checkpoint))
        if self.sampling_noise_scale is not None:
            if self.sampling_noise_scale < 0:
                raise ValueError(
                    f"sampling noise scale must be >= 0, got {self.sampling_noise_scale}"
                )
            # Each model that samples from flow noise says how (TacVLA's expert, the U-Net
            # head, the privileged MLP), and refuses where its objective draws none.
            set_scale = getattr(model, "set_sampling_noise_scale", None)
            if set_scale is None:
                raise ValueError(f"method {method.name!r} does not sample from flow noise")
            set_scale(self.sampling_noise_scale)
        needs = EnvNeeds(method.point_cloud, method.environment_state)
        return method.wrap(model), method.name, method.execute_steps(model.config), needs


@dataclass(frozen=True)
class EnvNeeds:
    """What the evaluation env must add to its observations for a policy."""

    point_cloud: bool = False  # DP3
    environment_state: bool = False  # diagnostic policies: the privileged object pose
    # where position actions start (`tacvla.sim.env.POSITION_STEPS`): as in the policy's
    # demonstrations (the evaluation plan's `position_steps`)
    position_steps: str = "target"


# (task, condition, image_size, needs) -> (env, prompt)
EnvFactory = Callable[[str, str, int, EnvNeeds], tuple[Any, str]]


class TransformedObservations:
    """`env` whose observations pass through `transform` before the policy sees them (an
    `EnvFactory` can return one); everything else is the env's own."""

    def __init__(self, env: Any) -> None:
        self.env = env

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def transform(self, obs: dict[str, Any]) -> dict[str, Any]:
        raise NotImplementedError

    def reset(self, **kwargs: Any) -> tuple[dict[str, Any], dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        return self.transform(obs), info

    def step(self, action: Any) -> tuple[Any, ...]:
        obs, *rest = self.env.step(action)
        return (self.transform(obs), *rest)


def sim_env(task: str, condition: str, image_size: int, needs: EnvNeeds) -> tuple[Any, str]:
    """The simulated task under `condition`, and the task's prompt."""
    from tacvla.sim import make_env

    env = make_env(
        task,
        image_size=image_size,
        condition=condition,
        point_cloud=needs.point_cloud,
        privileged=needs.environment_state,
        position_steps=needs.position_steps,
    )
    return env, TASK_FACTS[task].prompt


@dataclass(frozen=True)
class EvalPlan:
    """What to run; see `tacvla eval --help` for the fields as flags."""

    tasks: tuple[str, ...] = TASK_IDS
    conditions: tuple[str, ...] = ("nominal",)
    cells: tuple[tuple[str, str], ...] | None = None  # (task, condition); None: tasks x conditions
    seeds: tuple[int, ...] = ()
    # TacVLA: start each re-planned chunk with this many actions the last one planned and
    # did not run (`ActionChunkBroker`; beyond the paper); 0: openpi's broker
    commit_steps: int = 0
    # Actions per chunk (None: the method's own, TacVLA 5 of 10, DP 8 of 16), re-planning
    # while the pad feels nothing, the temporal ensemble (`ChunkExecution`); the default:
    # openpi's broker
    execution: ChunkExecution = PAPER_EXECUTION
    max_steps: int | None = None  # None: the task's own time limit
    image_size: int = 96
    # Where each position action starts (`tacvla.sim.env.POSITION_STEPS`; beyond the paper):
    # the controller's target or the hand. None: as the policy's demonstrations did (its
    # export's record; the target for a policy that records none).
    position_steps: str | None = None
    workers: int = 1
    # Each worker's threads; None pools leave a library's default (benchmarks measure that).
    worker_threads: ThreadLimits = field(default_factory=ThreadLimits)
    method_label: str | None = None  # the id written in the records; None: the policy's
    videos: int = 0  # render the lowest-seed episode of the first N cells as mp4

    def cell_list(self) -> tuple[tuple[str, str], ...]:
        """(task, condition) pairs to run: `cells`, or every task under every condition."""
        return self.cells or tuple((t, c) for t in self.tasks for c in self.conditions)

    env_factory: EnvFactory = field(default=sim_env)


def evaluate(
    source: PolicySource, plan: EvalPlan, output_dir: str | Path, pool: Pool | None = None
) -> list[EpisodeRecord]:
    """Run every job of `plan` missing from `output_dir/episodes.jsonl`; returns all records
    of this plan's jobs (earlier ones included). In `pool` (`worker_pool`, kept across
    evaluations) when given, else in a pool of `plan.workers` started for this call, else
    (one worker) in this process."""
    output = Path(output_dir)
    path = output / EPISODES_FILE
    plan = stepping_as_trained(source, plan)
    jobs = [(t, c, s) for t, c in plan.cell_list() for s in plan.seeds]
    done = {(r.task, r.condition, r.seed): r for r in read_records(path)}
    todo = [job for job in jobs if job not in done]
    _log_run(output, source, plan, len(todo))
    run = _Run(source, plan, output)
    in_process = pool is None and plan.workers <= 1
    if todo and in_process:  # before the progress bar: a bad policy is one line alone
        # In this process, with the workers' limits: torch on every core spun in its OpenMP
        # barriers whenever another process shared the cores (22 s episodes instead of 1 s
        # in benchmarks/eval_throughput.py).
        _ENVS.clear()  # this process's envs live for one evaluation, a pool's for the pool's
        _open_run(run)
    elif todo:  # a policy that cannot open fails here, in one line, before any worker starts
        source.open()
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="eval", dynamic_ncols=True)
    with contextlib.ExitStack() as stack:
        stack.callback(bar.close)  # an error during the episodes starts on a line of its own
        if todo and in_process:
            results: Iterator[EpisodeRecord] = (_run_job((run, job)) for job in todo)
        elif todo:
            if pool is None:
                pool = stack.enter_context(worker_pool(plan.workers, plan.worker_threads))
            results = pool.imap_unordered(_run_job, [(run, job) for job in todo])
        else:
            results = iter(())
        successes = sum(r.success for r in done.values() if (r.task, r.condition, r.seed) in jobs)
        for record in results:
            append_record(path, record)
            done[(record.task, record.condition, record.seed)] = record
            successes += record.success
            bar.update(1)
            bar.set_postfix(success=f"{successes}/{bar.n}")
    return [done[job] for job in jobs]


def stepping_as_trained(source: PolicySource, plan: EvalPlan) -> EvalPlan:
    """`plan` with its `position_steps` resolved: the policy's record when None (the target
    where it records none). An explicit value the policy's record contradicts still runs
    (a probe may mean it), with a warning naming both."""
    recorded = source.position_steps()
    if plan.position_steps is None:
        return dataclasses.replace(plan, position_steps=recorded or "target")
    if recorded is not None and recorded != plan.position_steps:
        log.warning(
            "%s was trained on demonstrations stepping from the %s, and is evaluated stepping "
            "from the %s: its position actions will not mean what they meant in training",
            source.checkpoint,
            recorded,
            plan.position_steps,
        )
    return plan


def episode_settings(source: PolicySource, plan: EvalPlan) -> dict[str, Any]:
    """What an episode's outcome depends on beyond its policy, cell and seed."""
    return {
        "commit_steps": plan.commit_steps,
        **plan.execution.settings(),
        "max_steps": plan.max_steps,
        "image_size": plan.image_size,
        "sampling_noise_scale": source.sampling_noise_scale,
        "position_steps": plan.position_steps,
    }


def _log_run(output: Path, source: PolicySource, plan: EvalPlan, episodes: int) -> None:
    # Refuse settings other than those of the records already in `output` (records written
    # before runs.json existed are taken as this run's); log an invocation that runs some.
    path = output / RUNS_FILE
    runs = json.loads(path.read_text()) if path.is_file() else {}
    settings = episode_settings(source, plan)
    # a setting added after a runs.json was written: its absence meant the default
    recorded = {**PAPER_EXECUTION.settings(), **ADDED_RUN_SETTINGS, **runs.get("settings", {})}
    if runs and recorded != settings:
        differences = ", ".join(
            f"{k} {recorded.get(k)} there, {v} now"
            for k, v in settings.items()
            if recorded.get(k) != v
        )
        raise ValueError(
            f"{output} holds episodes run with other settings ({differences}): pass another "
            "output folder, or delete it to rerun"
        )
    if episodes == 0 and runs:
        return
    invocation = {
        **provenance.provenance(),
        "policy": source.checkpoint or source.remote,
        "episodes": episodes,
    }
    runs = {"settings": settings, "invocations": [*runs.get("invocations", []), invocation]}
    output.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(runs, indent=2) + "\n")


@contextlib.contextmanager
def worker_pool(workers: int, threads: ThreadLimits | None = None) -> Iterator[Pool]:
    """`workers` spawned processes that load numpy, torch and the renderer with `threads`
    (the limits are in their environment before they import anything, and set again at
    runtime by each evaluation), their progress bars off (the parent shows the jobs'). One
    pool serves many `evaluate(..., pool=)` calls (the benchmark's stages): each worker
    pays the imports once, keeps its simulated envs, and opens a policy when a job of
    another evaluation reaches it. Terminated on leaving the block, an error included.
    `threads`: None, one thread each (`ThreadLimits()`)."""
    threads = threads or ThreadLimits()
    context = multiprocessing.get_context("spawn")
    with child_environment(threads, {"TQDM_DISABLE": "1"}):
        pool = context.Pool(workers, limit_process_threads, (threads,))
    try:
        yield pool
        pool.close()
        pool.join()
    finally:
        pool.terminate()


# --- worker side: one policy and a cache of envs per process --------------------------------


@dataclass(frozen=True)
class _Run:
    """One `evaluate` call, as its jobs carry it to a worker."""

    source: PolicySource
    plan: EvalPlan
    output: Path


# The open evaluation's policy and what it needs (`_open_run`), in this process.
_WORKER: dict[str, Any] = {}
# (env factory, task, condition, image size, env needs) -> (env, prompt): kept across the
# evaluations a pool worker runs (an env is reset with each episode's seed).
_ENVS: dict[tuple[Any, ...], tuple[Any, str]] = {}


def default_workers(jobs: int | None = None) -> int:
    """Evaluation processes for `jobs` episodes: one per core (each single-threaded), never
    more than there are jobs."""
    return max(1, min(available_cores(), jobs if jobs is not None else available_cores()))


def _check_commits(policy: ChunkPolicy, method: str, commit_steps: int) -> None:
    from tacvla.model.inference import TacVLAChunkPolicy  # torch: only when asked

    if not isinstance(policy, TacVLAChunkPolicy):
        raise ValueError(
            f"commit_steps={commit_steps}: only an in-process TacVLA policy starts its chunk "
            f"with committed actions; {method} would ignore them"
        )


def _open_run(run: _Run) -> None:
    # This process's policy for `run`, replacing the last evaluation's.
    _WORKER.clear()
    limit_process_threads(run.plan.worker_threads)  # before the policy or an env starts a pool
    policy, method, execute_steps, needs = run.source.open()
    assert run.plan.position_steps is not None  # `evaluate` resolved it (stepping_as_trained)
    if run.plan.commit_steps:
        _check_commits(policy, method, run.plan.commit_steps)
    _WORKER.update(
        run=run,
        policy=policy,
        method=run.plan.method_label or method,
        execute_steps=execute_steps,  # the method's own; the plan's execution may override it
        needs=dataclasses.replace(needs, position_steps=run.plan.position_steps),
        checked_cells=set(),
    )


def _run_job(item: tuple[_Run, tuple[str, str, int]]) -> EpisodeRecord:
    run, (task, condition, seed) = item
    if _WORKER.get("run") != run:  # a pool worker's first job of this evaluation
        _open_run(run)
    plan = run.plan
    key = (plan.env_factory, task, condition, plan.image_size, _WORKER["needs"])
    if key not in _ENVS:
        _ENVS[key] = plan.env_factory(task, condition, plan.image_size, _WORKER["needs"])
    env, prompt = _ENVS[key]
    if (task, condition) not in _WORKER["checked_cells"]:
        policy_rule = metadata_rule(_WORKER["policy"].metadata)
        check_pad_rule(policy_rule, env.contact_rule, f"eval {task}")
        _WORKER["checked_cells"].add((task, condition))
    video = _video_recorder(plan, task, condition, seed)
    fields = run_episode(
        _WORKER["policy"],
        env,
        seed,
        _WORKER["execute_steps"],
        prompt,
        plan.max_steps,
        on_step=video.add if video else None,
        commit_steps=plan.commit_steps,
        execution=plan.execution,
    )
    if video is not None:
        video.write(run.output / "videos" / f"{task}_{condition}_seed{seed}.mp4")
    return EpisodeRecord(method=_WORKER["method"], task=task, condition=condition, **fields)


class _EpisodeFrames:
    """Collects what a rollout video shows: both cameras, the pad, the gate's flag."""

    def __init__(self) -> None:
        self.cameras: list[list[Any]] = []
        self.tactile: list[Any] = []
        self.contact: list[bool] = []

    def add(self, observation: Mapping[str, Any], step: BrokerStep) -> None:
        self.cameras.append([observation[key] for key in keys.IMAGE_KEYS if key in observation])
        self.tactile.append(observation[keys.TACTILE])
        self.contact.append(step["contact"])

    def write(self, path: Path) -> None:
        from tacvla.sim.video import render_episode_video

        if self.cameras:
            render_episode_video(self.cameras, self.tactile, self.contact, path)


def _video_recorder(plan: EvalPlan, task: str, condition: str, seed: int) -> _EpisodeFrames | None:
    filmed = plan.cell_list()[: plan.videos]
    return _EpisodeFrames() if (task, condition) in filmed and seed == min(plan.seeds) else None
