"""Can a tactile frame spliced from two instants be told from a real one? (issue #11, section 4)

    python benchmarks/tactile_splice.py --json results/bench/tactile_splice.json

The pad's ASCII format has no frame counter or checksum: bytes lost on the line from row
`k` of one frame to row `k` of a later one (the blank line between them included) leave a
frame of the right size, rows 0..k-1 from the first instant and k..14 from the second,
which `FrameParser` accepts. This script measures whether a discontinuity statistic could
flag such frames, and at what false-alarm rate on natural frames:

  row_jump     max over row boundaries of the median over columns of |row r - row r-1|:
               a splice leaves a step across the whole row; so does a press's straight edge.
  jump_change  the same step, minus the step at that boundary in the frame before or the
               frame after, whichever is closer: a splice leaves a step that neither
               neighbour has; a press's edge is in its neighbours too. Needs the next frame,
               so a reader could only count a splice one frame late.

Sources of natural frames, each a list of streams (episodes):
  dataset:<task>  the simulated pad's maps in the recorded LeRobot datasets (10 fps)
  sim100:<task>   the simulated pad read at 100 Hz inside the physics loop of scripted
                  episodes (a device's rate; the pad's noise and drift model included)
  fake            `FakeTactileDevice` frames: baseline, noise and a smooth moving press
  recording:<n>   `tacvla tactile monitor --record` files (`raw`), where given: real pads

Splices are built inside each stream from consecutive frames A (rows < k) and B (rows >= k)
for every k, with the frames before A and after B as neighbours. Most such splices change
little (A and B are 10 ms apart at 100 Hz); "material" ones differ from both A and B by more
than `--material-counts` at some taxel, and only those matter to a policy.

Decision rule (written before measuring): the reader counts suspected splices only if one
threshold keeps false alarms at or below 0.1% of natural frames on every source (about one
per 10 s at 100 Hz; real splices need a byte loss that ends exactly on a line boundary, far
rarer) while flagging at least half of the material splices on every source.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import tyro

from tacvla import keys
from tacvla.provenance import write_result_json

DATASETS = Path("cache/benchmark/full_flow/data")
MAX_FALSE_ALARM = 1e-3
MIN_DETECTION = 0.5


@dataclasses.dataclass(frozen=True)
class Args:
    datasets: tuple[Path, ...] = (DATASETS / "tight_shaft", DATASETS / "in_box")
    """recorded LeRobot v3 datasets (missing ones are skipped)"""
    sim_tasks: tuple[str, ...] = ("tight_shaft", "in_box")
    sim_episodes: int = 10
    fake_frames: int = 5000
    recordings: tuple[Path, ...] = ()
    """`.arrows` recordings of a real pad (`tacvla tactile monitor --record`)"""
    material_counts: float = 20.0
    gaps: tuple[int, ...] = (1, 10)
    """B is this many frames after A (1: only the blank line's neighbours lost)"""
    thresholds: tuple[float, ...] = (5.0, 10.0, 20.0, 40.0)
    json: Path | None = None


# ----- statistics: (previous, frame, following) (rows, cols) int16 -> score ---------------
def row_jump(previous: np.ndarray, frame: np.ndarray, following: np.ndarray) -> float:
    steps = np.abs(np.diff(frame, axis=0))  # (rows - 1, cols)
    return float(np.median(steps, axis=1).max())


def jump_change(previous: np.ndarray, frame: np.ndarray, following: np.ndarray) -> float:
    steps = np.diff(frame, axis=0)  # (rows - 1, cols)
    unexplained = np.minimum(
        np.abs(steps - np.diff(previous, axis=0)), np.abs(steps - np.diff(following, axis=0))
    )
    return float(np.median(unexplained, axis=1).max())


STATISTICS: dict[str, Callable[[np.ndarray, np.ndarray, np.ndarray], float]] = {
    "row_jump": row_jump,
    "jump_change": jump_change,
}


# ----- sources of natural frames -----------------------------------------------------------
def _as_counts(frames: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(frames), 0, 255).astype(np.int16)  # what the wire can carry


def dataset_streams(root: Path) -> list[np.ndarray]:
    from tacvla.data.lerobot_v3 import LeRobotV3Dataset

    frames = LeRobotV3Dataset(root).frames()
    tactile, episodes = _as_counts(frames[keys.TACTILE]), frames["episode_index"]
    return [tactile[episodes == e] for e in np.unique(episodes)]


def sim_streams(task: str, episodes: int, every: int = 5) -> list[np.ndarray]:
    """The pad read every `every` physics steps (0.002 s each) of scripted episodes."""
    from tacvla import sim

    env = sim.make_env(task, image_size=32)
    expert = sim.make_demonstrator(env)
    physics_step, frames, count = env.task.physics_step, [], [0]

    def read_pad_too(model: Any, data: Any) -> None:
        physics_step(model, data)
        count[0] += 1
        if count[0] % every == 0:
            frames.append(env.pad.read(data))

    env.task.physics_step = read_pad_too  # type: ignore[method-assign]
    streams = []
    for seed in range(episodes):
        observation, _ = env.reset(seed=seed)
        expert.reset(seed=seed)
        frames.clear()
        done = False
        while not done:
            action = np.asarray(expert.act(observation), dtype=np.float32)
            observation, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
        streams.append(_as_counts(np.stack(frames)))
    env.close()
    return streams


def fake_streams(count: int) -> list[np.ndarray]:
    """Taps (up and down in 0.5 s at 100 Hz) whose centre wanders over the pad."""
    from tacvla.hardware.fake_device import FakeTactileDevice

    device = FakeTactileDevice(seed=1)
    rng, frames = np.random.default_rng(1), []
    try:
        center = np.array([7.0, 3.5])
        for t in range(count):
            center = np.clip(center + rng.normal(0, 0.05, 2), 0, (14, 7))
            force = max(0.0, 200 * np.sin(2 * np.pi * t / 50))  # a 0.5 s tap cycle
            device.press(force, (float(center[0]), float(center[1])))
            frames.append(device.frame())
    finally:
        device.disappear()
    return [np.stack(frames).astype(np.int16)]


def recording_streams(path: Path) -> list[np.ndarray]:
    from tacvla.hardware.monitor import load_recording

    return [load_recording(path)["raw"].astype(np.int16)]


# ----- measurement -------------------------------------------------------------------------
def triples(streams: list[np.ndarray]) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    for stream in streams:
        for t in range(1, len(stream) - 1):
            yield stream[t - 1], stream[t], stream[t + 1]


def splices(
    streams: list[np.ndarray], gap: int, material_counts: float
) -> Iterator[tuple[tuple[np.ndarray, np.ndarray, np.ndarray], bool]]:
    """((previous, spliced, following), material): rows < k of frame t, rows >= k of frame
    t + gap (the frames between lost with the bytes), for every k."""
    for stream in streams:
        for t in range(1, len(stream) - gap - 1):
            previous, first, second, following = stream[[t - 1, t, t + gap, t + gap + 1]]
            for k in range(1, first.shape[0]):
                spliced = np.concatenate([first[:k], second[k:]])
                differs = min(np.abs(spliced - first).max(), np.abs(spliced - second).max())
                yield (previous, spliced, following), bool(differs > material_counts)


@dataclasses.dataclass
class Scores:
    natural: dict[str, np.ndarray]  # statistic -> (frames,)
    spliced: dict[int, dict[str, np.ndarray]]  # gap -> statistic -> (splices,)
    material: dict[int, np.ndarray]  # gap -> (splices,) bool


def measure(streams: list[np.ndarray], args: Args) -> Scores:
    natural = {
        name: np.array([statistic(*triple) for triple in triples(streams)])
        for name, statistic in STATISTICS.items()
    }
    spliced, material = {}, {}
    for gap in args.gaps:
        made = list(splices(streams, gap, args.material_counts))
        material[gap] = np.array([is_material for _, is_material in made], dtype=bool)
        spliced[gap] = {
            name: np.array([statistic(*triple) for triple, _ in made])
            for name, statistic in STATISTICS.items()
        }
    return Scores(natural, spliced, material)


def _rate(flags: np.ndarray) -> float:
    return float(flags.mean()) if flags.size else float("nan")


def main(args: Args) -> dict[str, Any]:
    sources: dict[str, list[np.ndarray]] = {}
    for root in args.datasets:
        if (root / "meta" / "info.json").is_file():
            sources[f"dataset:{root.name}"] = dataset_streams(root)
        else:
            print(f"skipping {root}: not a dataset here")
    for task in args.sim_tasks:
        sources[f"sim100:{task}"] = sim_streams(task, args.sim_episodes)
    if args.fake_frames:
        sources["fake"] = fake_streams(args.fake_frames)
    for path in args.recordings:
        sources[f"recording:{path.name}"] = recording_streams(path)
    measured = {source: measure(streams, args) for source, streams in sources.items()}

    # per statistic, the lowest threshold with <= 0.1% false alarms on every source
    strict = {
        name: max(
            float(np.quantile(m.natural[name], 1 - MAX_FALSE_ALARM, method="higher"))
            for m in measured.values()
        )
        for name in STATISTICS
    }
    print(
        f"{'source':20} {'frames':>6} {'gap':>3} {'material':>8} {'statistic':11} "
        f"{'threshold':>12} {'false alarm':>11} {'detected':>8} {'of material':>11}"
    )
    table: dict[str, Any] = {}
    for source, m in measured.items():
        table[source] = {
            "frames": len(m.natural["row_jump"]),
            "natural_p99.9": {
                name: float(np.quantile(m.natural[name], 0.999, method="higher"))
                for name in STATISTICS
            },
            "gaps": {},
        }
        for gap in args.gaps:
            material = m.material[gap]
            entry: dict[str, Any] = {
                "splices": int(material.size),
                "material_fraction": _rate(material),
                "statistics": {},
            }
            for name in STATISTICS:
                rows = {}
                labelled = [*((f"{t:g}", t) for t in args.thresholds), ("strict", strict[name])]
                for label, threshold in labelled:
                    detected = m.spliced[gap][name] > threshold
                    row = {
                        "threshold": threshold,
                        "false_alarm": _rate(m.natural[name] > threshold),
                        "detected": _rate(detected),
                        "detected_material": _rate(detected[material]),
                    }
                    rows[label] = row
                    print(
                        f"{source:20} {table[source]['frames']:6d} {gap:3d} "
                        f"{entry['material_fraction']:8.1%} {name:11} "
                        f"{label + f' {threshold:.1f}' if label == 'strict' else label:>12} "
                        f"{row['false_alarm']:11.3%} {row['detected']:8.1%} "
                        f"{row['detected_material']:11.1%}"
                    )
                entry["statistics"][name] = rows
            table[source]["gaps"][str(gap)] = entry

    def meets_rule(name: str) -> bool:
        return all(
            not entry["splices"]
            or not entry["material_fraction"]
            or entry["statistics"][name]["strict"]["detected_material"] >= MIN_DETECTION
            for source in table.values()
            for entry in source["gaps"].values()
        )

    usable = [name for name in STATISTICS if meets_rule(name)]
    verdict = (
        f"count suspected splices with {usable[0]} above {strict[usable[0]]:g}"
        if usable
        else "no statistic meets the rule: document the limit, count nothing"
    )
    for source, entry in table.items():
        print(f"{source:20} 99.9th percentile of natural frames: {entry['natural_p99.9']}")
    print(f"strict thresholds (<= {MAX_FALSE_ALARM:.1%} false alarms on every source): {strict}")
    print(f"verdict: {verdict}")
    result = {
        "rule": {
            "max_false_alarm": MAX_FALSE_ALARM,
            "min_detected_material": MIN_DETECTION,
            "material_counts": args.material_counts,
        },
        "strict_thresholds": strict,
        "sources": table,
        "verdict": verdict,
    }
    if args.json is not None:
        write_result_json(args.json, result)
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
