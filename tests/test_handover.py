"""`benchmarks/handover.py`: each model's own benchmark episodes beside the same seeds
handed over at the expert's grasp pose, and methods compared on the handed-over ones."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from benchmark_scripts import load
from tacvla.benchmark.profiles import PROFILES
from tacvla.evaluate.report import append_record
from tacvla.evaluate.rollout import EpisodeRecord

handover = load("handover")

SEEDS = (1_000_000, 1_000_001, 1_000_002, 1_000_003)


def _own(path: Path, method: str, solved: set[int], seeds: tuple[int, ...] = SEEDS) -> None:
    for seed in seeds:
        record = EpisodeRecord(
            method, "slide_pull", "nominal", seed, seed in solved, 50, 12, 30, 1.0
        )
        append_record(path, record)


def _handed(out: Path, method: str, solved: set[int], seeds: tuple[int, ...] = SEEDS) -> None:
    rows = [{"seed": s, "success": s in solved} for s in seeds]
    path = handover.cell_file(out, method, "slide_pull", "nominal")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"episodes": rows}))


def _cells(tmp_path: Path) -> list:
    return handover.read_cells(
        tmp_path / "out", tmp_path / "episodes.jsonl", ("tacvla", "no_tactile"), ("slide_pull",),
        ("nominal",),
    )  # fmt: skip


def test_the_report_sets_each_models_own_outcome_beside_its_handover(tmp_path: Path) -> None:
    episodes, out = tmp_path / "episodes.jsonl", tmp_path / "out"
    _own(episodes, "tacvla", {1_000_000})
    _own(episodes, "no_tactile", {1_000_000, 1_000_001})
    _handed(out, "tacvla", {1_000_000, 1_000_001, 1_000_002, 1_000_003})
    _handed(out, "no_tactile", {1_000_000})
    text = handover.report(_cells(tmp_path), "full_seed2")
    tacvla = next(line for line in text.splitlines() if line.startswith("| TacVLA |"))
    # own 1 -> handed 4; 3 approach failures fixed, none still failing
    assert "| 1 -> 4 | 1 -> 4 of 4 | 3 | 0 (own successes lost: 0) |" in tacvla
    no_tactile = next(line for line in text.splitlines() if line.startswith("| pi0.5 (no"))
    # own 2 -> handed 1: no failure fixed, the handover lost one of its own successes
    assert "| 2 -> 1 | 2 -> 1 of 4 | 0 | 3 (own successes lost: 1) |" in no_tactile


def test_methods_are_paired_on_the_handed_over_seeds(tmp_path: Path) -> None:
    episodes, out = tmp_path / "episodes.jsonl", tmp_path / "out"
    for method in ("tacvla", "no_tactile"):
        _own(episodes, method, set())
    _handed(out, "tacvla", {1_000_000, 1_000_001, 1_000_002})
    _handed(out, "no_tactile", {1_000_002, 1_000_003})
    only_a, only_b, p = handover.paired(_cells(tmp_path), "tacvla", "no_tactile")
    assert (only_a, only_b) == (2, 1)
    assert p == pytest.approx(1.0)  # 3 disagreements split 2:1, two-sided


def test_a_cell_with_other_seeds_than_the_benchmarks_is_refused(tmp_path: Path) -> None:
    episodes, out = tmp_path / "episodes.jsonl", tmp_path / "out"
    for method in ("tacvla", "no_tactile"):
        _own(episodes, method, set())
        _handed(out, method, set(), seeds=SEEDS[:3])
    with pytest.raises(ValueError, match="different seeds"):
        _cells(tmp_path)


def test_a_missing_cell_names_what_is_missing(tmp_path: Path) -> None:
    _own(tmp_path / "episodes.jsonl", "tacvla", set())
    _own(tmp_path / "episodes.jsonl", "no_tactile", set())
    _handed(tmp_path / "out", "tacvla", set())
    with pytest.raises(FileNotFoundError, match="no_tactile slide_pull nominal"):
        _cells(tmp_path)


def test_the_models_and_execution_are_the_profiles() -> None:
    profile = PROFILES["full_seed2"]
    policy = handover.policy_path(profile, Path("cache/benchmark"), "tacvla", "slide_pull")
    assert policy == Path(
        "cache/benchmark/full_lossless_regression/train_seed2/tacvla/slide_pull/policy"
    )
    args = handover.trace_args(profile, policy, "slide_pull", "block_camera")
    assert args.expert_until == "grasp" and args.condition == "block_camera"
    execution = profile.execution
    assert (args.execute_steps, args.ensemble, args.ensemble_statistic) == (
        execution.execute_steps, execution.ensemble, execution.statistic,
    )  # fmt: skip
    assert (args.execute_steps, args.ensemble_statistic) == (1, "median")
    assert args.image_size == profile.image_size


def test_an_episode_row_is_plain_json() -> None:
    from tacvla.evaluate.grasp import GraspTrace

    grasp = GraspTrace(steps=np.int64(120), held=np.int64(11), grasp_dz=np.float64(0.018))
    grasp.success = np.bool_(False)
    row = json.loads(json.dumps(handover.episode_row(1_000_015, grasp)))
    assert row["seed"] == 1_000_015 and row["held"] == 11 and row["success"] is False
    assert row["grasp_dz"] == pytest.approx(0.018)


def test_the_methods_are_compared_per_condition_and_over_all() -> None:
    def cell(method: str, condition: str, handed: set[int]) -> object:
        seeds = frozenset(SEEDS)
        return handover.Cell(method, "slide_pull", condition, frozenset(), frozenset(handed), seeds)

    cells = [
        cell("tacvla", "nominal", {1_000_000}),
        cell("tacvla", "block_camera", set(SEEDS)),
        cell("no_tactile", "nominal", {1_000_000, 1_000_001}),
        cell("no_tactile", "block_camera", set()),
    ]
    text = handover.report(cells, "full_seed3")
    assert "| TacVLA | 0 -> 1 of 4 | 0 -> 4 of 4 | 0 -> 5 of 8 |" in text
    pair = next(line for line in text.splitlines() if line.startswith("| TacVLA vs"))
    # nominal 0 : 1, blocked 4 : 0, all 4 : 1
    assert pair.startswith("| TacVLA vs pi0.5 (no tactile) | 0 : 1, p = 1 | 4 : 0, p = 0.12 |")
    assert pair.endswith("| 4 : 1, p = 0.38 |")


def test_a_task_and_condition_the_benchmark_never_ran_is_left_out(tmp_path: Path) -> None:
    episodes, out = tmp_path / "episodes.jsonl", tmp_path / "out"
    for method in ("tacvla", "no_tactile"):
        _own(episodes, method, {1_000_000})
        _handed(out, method, {1_000_000})
    cells = handover.read_cells(
        out, episodes, ("tacvla", "no_tactile"), ("slide_pull",), ("nominal", "block_camera")
    )
    assert {(c.method, c.condition) for c in cells} == {
        ("tacvla", "nominal"),
        ("no_tactile", "nominal"),
    }


def test_run_skips_the_cells_the_profile_does_not_run(tmp_path: Path, monkeypatch) -> None:
    ran: list[tuple[str, str]] = []

    def cell(profile, policy, task, condition, grasp_offset_mm=0.0):
        ran.append((task, condition, grasp_offset_mm))
        return []

    monkeypatch.setattr(handover, "run_cell", cell)
    experts: list[tuple[str, float]] = []
    monkeypatch.setattr(
        handover, "expert_rows", lambda p, t, mm: experts.append((t, mm)) or [{"success": True}]
    )
    monkeypatch.setattr(handover, "policy_path", lambda *a: tmp_path)  # exists
    args = handover.Args(
        "run", profile="full_seed2", out=str(tmp_path / "out"), methods=("tacvla",),
        tasks=("slide_pull", "in_box"), grasp_offset_mm=4.0,
    )  # fmt: skip
    handover.run(args)
    assert ran == [
        ("slide_pull", "nominal", 4.0),
        ("slide_pull", "block_camera", 4.0),
        ("in_box", "nominal", 4.0),
    ]
    assert [t for t, _ in experts] == ["slide_pull", "in_box"]  # the control, once per task
    assert {mm for _, mm in experts} == {4.0}
    written = json.loads(
        handover.cell_file(tmp_path / "out", "tacvla", "in_box", "nominal").read_text()
    )
    assert written["grasp_offset_mm"] == 4.0


def test_cells_run_with_another_grasp_offset_are_refused(tmp_path: Path) -> None:
    _own(tmp_path / "episodes.jsonl", "tacvla", set())
    _handed(tmp_path / "out", "tacvla", set())  # no offset recorded: 0 mm
    with pytest.raises(ValueError, match=r"0\.0 mm grasp offset, not 3\.0"):
        handover.read_cells(tmp_path / "out", tmp_path / "episodes.jsonl", ("tacvla",),
                            ("slide_pull",), ("nominal",), grasp_offset_mm=3.0)  # fmt: skip


def test_the_experts_own_count_from_the_same_grasps_is_reported(tmp_path: Path) -> None:
    path = handover.cell_file(tmp_path, handover.EXPERT, "slide_pull", "nominal")
    path.write_text(json.dumps({"episodes": [{"success": s} for s in (True, True, False)]}))
    expert = handover.read_expert(tmp_path, ("slide_pull", "tight_shaft"))
    assert expert == {"slide_pull": (2, 3)}  # T1 was not traced: left out
    cell = handover.Cell(
        "tacvla", "slide_pull", "nominal", frozenset(), frozenset(), frozenset(SEEDS)
    )
    text = handover.report([cell], "full_seed4", grasp_offset_mm=4.0, expert=expert)
    assert "aimed 4 mm off the object's centre" in text
    assert "The scripted expert itself, from the same grasps: T4 slide pull 2/3." in text
