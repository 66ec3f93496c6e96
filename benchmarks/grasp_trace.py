"""Where a trained policy's gripper goes, next to the scripted expert's, on one seed.

    python benchmarks/grasp_trace.py cache/benchmark/full_flow/train/tacvla/all/policy \\
        --task tight_shaft --seed 0

Prints one row every `--every` control steps for the expert, then for the policy: the
gripper's horizontal distance to the object (mm), its height above it (mm), the gripper
command, whether both pads hold the object, whether the task's lock is open and whether the
object is off its mount (privileged simulator state), the hand's height in the world frame
(mm), the tactile pad's summed reading (what the policy feels), and the hand's and the
object's yaw about world z (degrees; T3's twist unlocks at 85). A seed below
1,000,000 is a demonstration seed (the policy may have trained on it); from 1,000,000 on it
is an evaluation seed. This is how the README's "closes 3-4 cm beside the object" was read.

With `--summary N` it rolls the policy out on N seeds from `--seed` and prints one row per
episode instead: where it fails (closest approach before closing the gripper, steps holding
the object, the horizontal hand-to-object distance and the hand's height above the object's
centre when it first holds, the highest gripper command while holding, steps holding it
with the task's lock open, steps holding it commanded open away from the bowl, the largest
yaw the hand turned while holding and the largest yaw the object turned (T3's twist, which
unlocks at 85 degrees), steps the pad felt contact with the object not in hand (in-box: the
box floor under an empty hand), whether the object came off its mount, the hand's highest
point holding it once off (`top mm`, world frame; the expert carries at about 200), the
object's closest horizontal approach to the bowl's centre once off (`bowl mm`; the bowl's
inner half-width is 75), and whether it reached the bowl). On press clip the lock opens
only with the pads on the tabs under a command above 0.55 (the expert closes at 0.45, then
squeezes at 0.55 and 0.65). `--state-z-floor`, `--state-clip`, `--blank-tactile` and
`--pad-only-holding` alter what the policy reads, as probes of what
drives it; `--expert-until PHASE` hands the episode to the policy once the scripted expert
reaches a phase (for example a grasp the policy did not have to find).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Literal

import numpy as np
import torch
import tyro

from tacvla import keys
from tacvla.evaluate.grasp import GraspTrace, hand_yaw, object_yaw, trace_grasp
from tacvla.methods import exported_position_steps, load_exported
from tacvla.model.tactile import shift_rows
from tacvla.serve.broker import ActionChunkBroker, ChunkExecution
from tacvla.sim import STATE_NAMES, TASKS, make_env
from tacvla.sim.demonstrator import Demonstrator
from tacvla.sim.tasks import make_demonstrator

STATE_Z = STATE_NAMES.index("ee_z")
ExpertPhase = Literal["descend", "grasp", "extract"]  # where `--expert-until` hands over


@dataclasses.dataclass(frozen=True)
class Args:
    policy: tyro.conf.Positional[str]
    """Exported policy folder (`<train output>/policy`)."""
    task: str = "tight_shaft"
    condition: str = "nominal"
    """The episode's condition (`tacvla.sim.perturbations.CONDITIONS`), e.g. in-box's
    `human_disturbance`."""
    seed: int = 0
    every: int = 5
    image_size: int = 96
    summary: int = 0
    """Roll out this many seeds and print one row per episode (no per-step trace)."""
    state_z_floor: float | None = None
    """A probe: the policy reads max(z, this) as its hand's height (m) in the state; the
    images and the simulator are unchanged."""
    state_clip: bool = False
    """A probe: the policy reads its state clipped to its demonstrations' [q01, q99] (the
    normalized [-1, 1], where pi0.5's 256 state bins saturate); the simulator is unchanged."""
    blank_tactile: bool = False
    """A probe: the policy reads an untouched pad (all zeros; a TacVLA gate stays closed)."""
    pad_only_holding: bool = False
    """A probe (privileged): the policy reads an untouched pad whenever the object is not in
    hand, as a pad that felt only the object would: what contact with anything else (the
    in-box floor under an empty hand) does to it."""
    tactile_shift_rows: int = 0
    """A probe: the policy reads the pad image moved this many taxel rows (of 15) down, or up
    if negative, zero-filled: where on the pad the object touches, without moving it."""
    execute_steps: int | None = None
    """Actions the policy runs per chunk before re-planning (None: its config's)."""
    free_steps: int | None = None
    """Actions run from a chunk inferred while the pad (the task's contact rule) feels
    nothing, `execute_steps` from one inferred in contact (`ChunkExecution(free_steps=...)`)."""
    ensemble: float | None = None
    """With --free-steps 1 (or --execute-steps 1): the temporal ensemble of the free-space
    (or all) chunks, decay m (`ChunkExecution(ensemble=...)`)."""
    ensemble_statistic: Literal["mean", "median"] = "mean"
    """The ensemble's weighted mean (ACT's) or weighted median (`ChunkExecution`)."""
    ensemble_window: int | None = None
    """The ensemble's newest chunks only, at most this many (`ChunkExecution(window=...)`)."""
    commit_steps: int = 0
    """TacVLA: start each re-planned chunk with this many actions the last one planned and
    did not run (`ActionChunkBroker(commit_steps=...)`)."""
    chunks: bool = False
    """Per-step trace: also print every chunk the policy infers, its gripper commands and
    its height steps (mm), whether or not they run."""
    expert_until: ExpertPhase | None = None
    """A probe: the scripted expert acts until its phase machine enters this phase
    (`descend`: hovering above the object; `grasp`: at the grasp pose, hand open; `extract`:
    holding it, before the mechanism), then the policy takes over (its chunk queue starts
    empty at the handover)."""
    position_steps: str | None = None
    """Where each position action starts (`tacvla.sim.env.POSITION_STEPS`). None: as the
    policy's demonstrations were recorded (`tacvla collect --position-steps`), which its
    export records (the target for a policy exported before it did)."""
    still_while_locked: bool = False
    """A probe (privileged): the policy's position steps are dropped (its rotation and grip
    kept) while the hand holds the object with the task's lock closed. The controller's
    target is where the steps add up (`TacVLAEnv._move_target`), so steps the hand cannot
    take against a locked object wind the target up, up to 4 cm from the hand, and its pull
    slides the grip; this shows what that windup costs."""
    grasp_offset_mm: float = 0.0
    """A probe, with --expert-until: the expert aims its approach and grasp this many mm off
    the object's centre, horizontally, in a direction drawn per seed (`grasp_offset`), so the
    policy takes over from a grasp placed wrong by that much."""


class _ChunkPrinter:
    """A policy that prints each chunk the wrapped `policy` infers."""

    def __init__(self, policy: Any) -> None:
        self.policy = policy

    def reset(self) -> None:
        self.policy.reset()

    def infer(self, observation: dict) -> dict:
        chunk = self.policy.infer(observation)
        actions = np.asarray(chunk["actions"])
        print(f"  chunk grip {np.array2string(actions[:, 6], precision=2)}")
        print(f"  chunk dz mm {np.array2string(actions[:, 2] * 1000, precision=1)}")
        return chunk

    def observe(self, observation: dict) -> None:
        if hasattr(self.policy, "observe"):  # a policy with a history (the baselines)
            self.policy.observe(observation)


class _StateClipper:
    """A policy that reads `observation[keys.STATE]` clipped to [low, high]."""

    def __init__(self, policy: Any, low: np.ndarray, high: np.ndarray) -> None:
        self.policy, self.low, self.high = policy, low, high

    def reset(self) -> None:
        self.policy.reset()

    def _clipped(self, observation: dict) -> dict:
        state = np.clip(np.asarray(observation[keys.STATE]), self.low, self.high)
        return {**observation, keys.STATE: state}

    def infer(self, observation: dict) -> dict:
        return self.policy.infer(self._clipped(observation))

    def observe(self, observation: dict) -> None:
        if hasattr(self.policy, "observe"):  # a policy with a history (the baselines)
            self.policy.observe(self._clipped(observation))


def state_clipper(policy: Any, model: Any) -> _StateClipper:
    """`policy` reading its state clipped to `model`'s quantile range [q01, q99]."""
    normalizer = getattr(model, "state_normalizer", None)
    if normalizer is None or normalizer.mode != "quantile":
        raise ValueError("--state-clip needs a policy whose state has quantile normalization")
    offset, scale = (t.detach().cpu().numpy() for t in (normalizer.offset, normalizer.scale))
    return _StateClipper(policy, offset - scale, offset + scale)


def _step_row(who: str, env: Any, obs: dict, action: np.ndarray, step: int) -> str:
    obj, hand = env.task.object_pos(env.data), env.ee_pos()
    lead = env.target_pos - hand  # where the controller's target runs ahead of the hand
    return (
        f"{who:<7} {step:>4} {np.linalg.norm(hand[:2] - obj[:2]) * 1000:>8.1f} "
        f"{(hand[2] - obj[2]) * 1000:>8.1f} {action[6]:>6.2f} {env.object_in_hand()!s:>5} "
        f"{env.task.unlocked(env.data)!s:>8} {env.task.released(env.data)!s:>5} "
        f"{hand[2] * 1000:>6.0f} {obs[keys.TACTILE].sum():>7.0f} "
        f"{np.rad2deg(hand_yaw(env)):>8.1f} {np.rad2deg(object_yaw(env)):>7.1f} "
        f"{np.linalg.norm(lead[:2]) * 1000:>7.1f} {lead[2] * 1000:>6.1f}"
    )


OFFSET_STREAM = 11  # the grasp offset's direction per seed: np.random.default_rng([seed, 11])


def grasp_offset(seed: int, mm: float) -> np.ndarray:
    """(3,) m: `mm` off horizontally, in a direction drawn from `seed`."""
    angle = np.random.default_rng([seed, OFFSET_STREAM]).uniform(0, 2 * np.pi)
    return mm / 1000 * np.array([np.cos(angle), np.sin(angle), 0.0])


def _expert(env: Any, seed: int, offset: np.ndarray | None = None) -> Demonstrator:
    """The task's scripted expert on `seed`; with `offset` ((3,) m), one that aims every move
    that far from where it locates the object (a grasp placed wrong on purpose)."""
    expert = make_demonstrator(env)
    expert.reset(seed)
    if offset is not None:
        locate = expert.locate
        expert.locate = lambda: locate() + offset  # type: ignore[method-assign]
    return expert


def _policy(
    args: Args, policy: Any, steps: int, prompt: str, env: Any, seed: int
) -> Callable[[dict], np.ndarray]:
    execution = ChunkExecution(
        free_steps=args.free_steps,
        ensemble=args.ensemble,
        statistic=args.ensemble_statistic,
        window=args.ensemble_window,
    )
    broker = ActionChunkBroker(policy, steps, args.commit_steps, execution, env.contact_rule)
    broker.reset()
    if args.grasp_offset_mm and not args.expert_until:
        raise ValueError("--grasp-offset-mm moves the expert's grasp: it needs --expert-until")
    offset = grasp_offset(seed, args.grasp_offset_mm) if args.grasp_offset_mm else None
    expert = _expert(env, seed, offset) if args.expert_until else None

    def act(obs: dict) -> np.ndarray:
        nonlocal expert
        if expert is not None:
            action = expert.act(obs)
            if expert.phase == args.expert_until:
                expert = None  # the policy acts from the next step on
            return action
        frame = {**obs, keys.PROMPT: prompt}
        if args.state_z_floor is not None:
            state = frame[keys.STATE].copy()
            state[STATE_Z] = max(state[STATE_Z], args.state_z_floor)
            frame[keys.STATE] = state
        blank = args.blank_tactile or (args.pad_only_holding and not env.object_in_hand())
        if blank and keys.TACTILE in frame:
            frame[keys.TACTILE] = np.zeros_like(frame[keys.TACTILE])
        if args.tactile_shift_rows and keys.TACTILE in frame:
            pad = torch.as_tensor(np.asarray(frame[keys.TACTILE], np.float32))[None]
            moved = shift_rows(pad, torch.tensor([args.tactile_shift_rows]))
            frame[keys.TACTILE] = moved[0].numpy()
        action = broker.step(frame)["action"]
        if args.still_while_locked and env.object_in_hand() and not env.task.unlocked(env.data):
            action = np.concatenate([np.zeros(3, action.dtype), action[3:]])
        return action

    return act


def _row(seed: int, grasp: GraspTrace) -> str:
    return (
        f"{seed:>8} {grasp.steps:>5} {grasp.closest * 1000:>10.1f} {grasp.held:>5} "
        f"{grasp.grasp_xy * 1000:>8.1f} {grasp.grasp_dz * 1000:>8.1f} "
        f"{grasp.grasp_speed * 1000:>9.2f} {np.rad2deg(grasp.grasp_yaw):>8.1f} "
        f"{grasp.slid_up * 1000:>8.1f} {grasp.max_grip:>8.2f} "
        f"{grasp.unlocked:>8} {grasp.opened:>6} {np.rad2deg(grasp.hand_turn):>9.0f} "
        f"{np.rad2deg(grasp.object_turn):>9.0f} {grasp.empty_touch:>11} "
        f"{grasp.off_mount!s:>9} {grasp.carry_top * 1000:>6.0f} {grasp.bowl_gap * 1000:>7.0f} "
        f"{grasp.in_bowl!s:>7} {grasp.success!s:>7}"
    )


def summarize(args: Args, method: Any, policy: Any, steps: int, prompt: str) -> None:
    print(f"{'seed':>8} {'steps':>5} {'closest mm':>10} {'held':>5} {'grasp mm':>8} "
          f"{'dz mm':>8} {'mm/step':>9} {'yaw deg':>8} {'slid mm':>8} {'max grip':>8} "
          f"{'unlocked':>8} {'opened':>6} {'hand deg':>9} {'turn deg':>9} "
          f"{'empty touch':>11} {'off mount':>9} {'top mm':>6} {'bowl mm':>7} {'in bowl':>7} "
          f"{'success':>7}")  # fmt: skip
    totals = np.zeros(5)
    for seed in range(args.seed, args.seed + args.summary):
        env = _make(args, method)
        grasp = trace_grasp(env, _policy(args, policy, steps, prompt, env, seed), seed)
        env.close()
        totals += [
            grasp.held > 0,
            grasp.unlocked > 0,
            grasp.off_mount,
            grasp.in_bowl,
            grasp.success,
        ]
        print(_row(seed, grasp))
    print(f"episodes that held / unlocked while held / came off / reached the bowl / succeeded: "
          f"{' / '.join(str(int(t)) for t in totals)} of {args.summary}")  # fmt: skip


def _make(args: Args, method: Any) -> Any:
    return make_env(
        args.task,
        image_size=args.image_size,
        condition=args.condition,
        point_cloud=method.point_cloud,
        privileged=method.environment_state,
        position_steps=args.position_steps,
    )


def trace(args: Args) -> None:
    if args.position_steps is None:
        recorded = exported_position_steps(args.policy)
        args = dataclasses.replace(args, position_steps=recorded or "target")
    method, model = load_exported(args.policy)
    policy = method.wrap(model)
    if args.state_clip:
        policy = state_clipper(policy, model)
    if args.chunks and not args.summary:
        policy = _ChunkPrinter(policy)
    prompt = TASKS[args.task].prompt
    steps = args.execute_steps or method.execute_steps(model.config)
    if args.summary:
        summarize(args, method, policy, steps, prompt)
        return
    print(f"{'who':<7} {'step':>4} {'dxy mm':>8} {'dz mm':>8} {'grip':>6} {'held':>5} "
          f"{'unlocked':>8} {'off':>5} {'z mm':>6} {'tactile':>7} {'hand deg':>8} "
          f"{'obj deg':>7} {'lead mm':>7} {'up mm':>6}")  # fmt: skip
    for who in ("expert", "policy"):
        env = _make(args, method)
        obs, info = env.reset(seed=args.seed)
        act = (
            _expert(env, args.seed).act
            if who == "expert"
            else _policy(args, policy, steps, prompt, env, args.seed)
        )
        step, done = 0, False
        while not done:
            action = np.asarray(act(obs))
            if step % args.every == 0:
                print(_step_row(who, env, obs, action, step))
            obs, _, terminated, truncated, info = env.step(action)
            step += 1
            done = info["success"] or terminated or truncated
        print(f"{who:<7} ends at step {step}: {'success' if info['success'] else 'failure'}")
        env.close()


if __name__ == "__main__":
    trace(tyro.cli(Args))
