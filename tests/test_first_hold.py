"""`benchmarks/first_hold.py`: each model's own episodes split by how far their first hold is
from the expert's on the same seed, checked against the benchmark's own outcomes."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from benchmark_scripts import load
from tacvla.evaluate.report import append_record
from tacvla.evaluate.rollout import EpisodeRecord

first_hold = load("first_hold")

SEEDS = (1_000_000, 1_000_001, 1_000_002)
EXPERT = first_hold.EXPERT


def _row(
    seed: int, success: bool, xy_mm: float | None, dz_mm: float = 2.0, step: int = 12,
    speed_mm: float = 0.3, yaw_deg: float = 0.0, slid_mm: float = 0.5,
) -> dict:  # fmt: skip
    held = xy_mm is not None
    return {
        "seed": seed, "success": success, "held": 30 if held else 0,
        "grasp_xy": xy_mm / 1000 if held else math.nan, "grasp_dz": dz_mm / 1000,
        "grasp_step": step if held else -1, "grasp_speed": speed_mm / 1000 if held else math.nan,
        "grasp_yaw": math.radians(yaw_deg) if held else math.nan, "slid_up": slid_mm / 1000,
    }  # fmt: skip


def _write(out: Path, method: str, rows: list[dict], condition: str = "nominal") -> None:
    path = first_hold.cell_file(out, method, "press_clip", condition)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"episodes": rows}))


def _own(path: Path, method: str, solved: set[int]) -> None:
    for seed in SEEDS:
        record = EpisodeRecord(
            method, "press_clip", "nominal", seed, seed in solved, 50, 12, 30, 1.0
        )
        append_record(path, record)


def test_the_offset_is_from_the_experts_first_hold_on_the_same_seed() -> None:
    expert = _row(0, True, xy_mm=1.0, dz_mm=2.0)
    assert first_hold.first_hold_offset(_row(0, True, 4.0, 6.0), expert) == pytest.approx(5.0)
    assert math.isnan(first_hold.first_hold_offset(_row(0, False, None), expert))
    assert math.isnan(first_hold.first_hold_offset(expert, _row(0, True, None)))


def _holds(tmp_path: Path, traced_success: bool = True) -> list:
    out, episodes = tmp_path / "out", tmp_path / "episodes.jsonl"
    _write(out, "expert", [_row(s, True, 1.0) for s in SEEDS])
    _write(out, "tacvla", [_row(SEEDS[0], True, 2.0, step=15),
                           _row(SEEDS[1], traced_success, 9.0, speed_mm=3.0, yaw_deg=-8.0,
                                slid_mm=10.5),
                           _row(SEEDS[2], False, None)])  # fmt: skip
    _own(episodes, "tacvla", {SEEDS[0], SEEDS[1]})
    return first_hold.read_holds("p1", out, episodes, ["tacvla"], ["press_clip"], ["nominal"])


def test_episodes_split_by_a_near_or_far_first_hold(tmp_path: Path) -> None:
    holds = _holds(tmp_path)
    assert [round(h.offset_mm, 1) for h in holds[:2]] == [1.0, 8.0] and not holds[2].held
    text = first_hold.report(holds, near_mm=5.0)
    # Solved 2/3; offsets 1 and 8 mm (median 4.5); near 1/1, far 1/1, never held 0/1.
    assert "| TacVLA | 2/3 | 4.5 | 1/1 | 1/1 | 0/1 |" in text
    assert "| `p1` | TacVLA | 2/3 | 4.5 | 1/1 | 1/1 | 0/1 |" in text
    assert "| T2 press clip | TacVLA | 2/3 | 4.5 | 1/1 | 1/1 | 0/1 |" in text
    tight = first_hold.report(holds, near_mm=10.0)
    assert "| TacVLA | 2/3 | 4.5 | 2/2 | 0/0 | 0/1 |" in tight


def test_first_holds_split_by_the_hands_speed_yaw_and_delay(tmp_path: Path) -> None:
    holds = _holds(tmp_path)
    assert (holds[0].speed_mm, holds[0].delay) == (pytest.approx(0.3), 3.0)
    assert holds[1].yaw_deg == pytest.approx(-8.0) and math.isnan(holds[2].speed_mm)
    assert holds[1].slid_mm == pytest.approx(10.5) and math.isnan(holds[2].slid_mm)
    text = first_hold.report(holds, near_mm=5.0, rest_mm=1.0, square_deg=5.0)
    # Two first holds: at rest and square (solved), moving 3 mm/step and turned 8 degrees
    # (solved); medians 1.65 mm/step, 4 degrees, 1.5 steps late, a 5.5 mm slide. Near ones:
    # the first only.
    assert "| TacVLA | 2 | 1.6 | 1/1 vs 1/1, p = 1 | 4.0 | 1/1 vs 1/1, p = 1 | 1.5 | 5.5 |" in text
    assert "| TacVLA | 1 | 0.3 | 1/1 vs 0/0 | 0.0 | 1/1 vs 0/0 | 3.0 | 0.5 |" in text
    assert "| T2 press clip | TacVLA | 2 | 1.6 | 1/1 vs 1/1, p = 1 | 4.0 |" in text
    moving = first_hold.report(holds, near_mm=5.0, rest_mm=5.0, square_deg=10.0)
    assert "| TacVLA | 2 | 1.6 | 2/2 vs 0/0 | 4.0 | 2/2 vs 0/0 | 1.5 | 5.5 |" in moving


def test_methods_are_compared_after_near_and_after_far_first_holds() -> None:
    def hold(profile: str, method: str, success: bool, offset: float):
        return first_hold.Hold(profile, method, "press_clip", "nominal", 0, success, offset)

    # Near: TacVLA 6/6 over two profiles, no tactile 0/6; far: 1/2 each.
    holds = [hold(p, "tacvla", True, 2.0) for p in ("p1", "p2") for _ in range(3)]
    holds += [hold(p, "no_tactile", False, 2.0) for p in ("p1", "p2") for _ in range(3)]
    holds += [hold("p1", m, ok, 9.0) for m in ("tacvla", "no_tactile") for ok in (True, False)]
    text = first_hold.report(holds, near_mm=5.0)
    assert "| TacVLA vs pi0.5 (no tactile) | 6/6 vs 0/6, p = 0.0022 | 1/2 vs 1/2, p = 1 |" in text
    assert "| `p2` | pi0.5 (no tactile) | 0/3 | 2.0 | 0/3 | 0/0 | 0/0 |" in text


def test_a_trace_that_ends_unlike_the_benchmarks_episode_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="traced success False, the benchmark's True"):
        _holds(tmp_path, traced_success=False)


def test_a_missing_cell_says_to_run_first(tmp_path: Path) -> None:
    _own(tmp_path / "episodes.jsonl", "tacvla", set())
    with pytest.raises(FileNotFoundError, match=r"first_hold\.py run"):
        first_hold.read_holds("p1", tmp_path, tmp_path / "episodes.jsonl", ["tacvla"],
                              ["press_clip"], ["nominal"])  # fmt: skip


def test_run_traces_the_policy_from_the_start_and_the_expert_once_per_task(
    tmp_path: Path, monkeypatch
) -> None:
    ran: list[tuple] = []

    def cell(profile, policy, task, condition, expert_until="grasp"):
        ran.append((task, condition, expert_until))
        return []

    monkeypatch.setattr(first_hold, "run_cell", cell)
    monkeypatch.setattr(first_hold, "expert_rows", lambda p, t: ran.append((t, EXPERT)) or [])
    monkeypatch.setattr(first_hold, "policy_path", lambda *a: tmp_path)  # exists
    args = first_hold.Args(
        "run", profiles=("full_seed2",), out=str(tmp_path), methods=("tacvla", "no_tactile"),
        tasks=("slide_pull", "in_box"),
    )  # fmt: skip
    first_hold.run(args)
    assert ran == [  # in-box is never run with the front camera blocked
        ("slide_pull", EXPERT),
        ("slide_pull", "nominal", None), ("slide_pull", "block_camera", None),
        ("slide_pull", "nominal", None), ("slide_pull", "block_camera", None),
        ("in_box", EXPERT), ("in_box", "nominal", None), ("in_box", "nominal", None),
    ]  # fmt: skip
    assert (tmp_path / "full_seed2" / "expert__in_box__nominal.json").exists()
