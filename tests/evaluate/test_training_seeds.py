"""`tacvla seeds`: methods across training seeds, with the training seed as the unit."""

from __future__ import annotations

import json

import pytest

from tacvla.evaluate.report import append_record
from tacvla.evaluate.rollout import EpisodeRecord
from tacvla.evaluate.training_seeds import (
    across_seeds,
    compare_methods,
    load_outcomes,
    main,
    sign_flip_exact,
)

EVAL_SEEDS = range(1_000_000, 1_000_010)


def test_sign_flip_exact_matches_fishers_permutation_test_on_darwins_plants():
    # Darwin's Zea mays, crossed minus self-fertilized heights in eighths of an inch: Fisher
    # (The Design of Experiments, 1935, section 21) counts 1726 of the 2^15 sign patterns
    # at least as extreme as the observed sum, 314, on both sides: p = 0.0527.
    plants = [49, -67, 8, 16, 6, 23, 28, 41, 14, 29, 56, 24, 75, 60, -48]
    assert sign_flip_exact(plants) == pytest.approx(1726 / 2**15)
    assert sign_flip_exact([3, 5, 2]) == 2 / 8  # the smallest p three seeds allow
    assert sign_flip_exact([5, -1]) == 1.0  # 4 is the smallest |sum| of the four patterns
    assert sign_flip_exact([0, 0]) == 1.0
    with pytest.raises(ValueError, match="at least one"):
        sign_flip_exact([])


def _write(folder, method, task, condition, solved):
    for seed in EVAL_SEEDS:
        record = EpisodeRecord(method, task, condition, seed, seed in solved, 10, None, 0, 0.1)
        append_record(folder / "episodes.jsonl", record)


def _solved(count):
    return set(EVAL_SEEDS[:count])


def _three_seeds(tmp_path):
    """Training seeds 0-2 of two methods. Disassembly (T1, T2 written): `tacvla` solves
    6 + 6 of each seed's 20; `no_tactile` 2 + 2, 6 + 6 and 3 + 3. In-box only at seeds 0, 1."""
    folders = []
    for seed, other in enumerate((2, 6, 3)):
        folder = tmp_path / f"train{seed}"
        for task in ("tight_shaft", "press_clip"):
            _write(folder, "tacvla", task, "block_camera", _solved(6))
            _write(folder, "no_tactile", task, "block_camera", _solved(other))
        if seed < 2:
            _write(folder, "tacvla", "in_box", "nominal", _solved(5))
        folders.append(str(folder))
    return folders


def test_each_training_seed_is_one_difference_and_the_pooled_test_pairs_every_episode(
    tmp_path,
):
    sources = _three_seeds(tmp_path)
    seeds = ["seed0", "seed1", "seed2"]
    outcomes = load_outcomes(sources)
    rows = {(r.method, r.group): r for r in across_seeds(outcomes, seeds)}
    assert rows[("tacvla", "disassembly")].successes == [12, 12, 12]
    assert rows[("no_tactile", "disassembly")].successes == [4, 12, 6]
    assert rows[("tacvla", "disassembly")].episodes == [20, 20, 20]
    assert rows[("tacvla", "disassembly")].one_rate_p == 1.0
    assert ("tacvla", "picking") not in rows  # seed 2 did not evaluate in-box
    (c,) = compare_methods(outcomes, seeds, ["tacvla", "no_tactile"])
    assert (c.a, c.b, c.condition, c.group) == (
        "tacvla",
        "no_tactile",
        "block_camera",
        "disassembly",
    )
    assert c.differences == [8, 0, 6]
    # |±8 ± 0 ± 6| >= 14 when the first and last signs agree: 4 of the 8 patterns (a seed
    # with no difference flips to itself, so it cannot add evidence).
    assert c.sign_flip_p == pytest.approx(4 / 8)
    assert c.smallest_attainable_p == 2 / 8
    assert (c.paired_episodes, c.only_a, c.only_b) == (60, 14, 0)
    assert c.mcnemar_p == pytest.approx(2 / 2**14)


def test_per_task_adds_each_task_and_labels_must_differ(tmp_path):
    sources = _three_seeds(tmp_path)
    groups = {group for _, _, group in load_outcomes(sources, per_task=True)}
    assert groups == {"disassembly", "tight_shaft", "press_clip", "picking"}  # in-box once
    with pytest.raises(ValueError, match="share a label"):
        load_outcomes([f"a={sources[0]}", f"a={sources[1]}"])
    with pytest.raises(ValueError, match="at least two"):
        load_outcomes(sources[:1])


def test_main_prints_writes_json_and_plots_and_refuses_unknown_methods(tmp_path, capsys):
    sources = _three_seeds(tmp_path)
    out, plot = tmp_path / "seeds.json", tmp_path / "seeds.png"
    main([*sources, "--methods", "tacvla", "no_tactile", "--json", str(out), "--plot", str(plot)])
    printed = capsys.readouterr().out
    assert (
        "| TacVLA | front camera blocked | disassembly | 12/20 | 12/20 | 12/20 | 60.0% |" in printed
    )
    assert "| +8, +0, +6 | 0.500 (0.250) | 60 | 14 | 0 |" in printed
    result = json.loads(out.read_text())
    assert [c["differences"] for c in result["comparisons"]] == [[8, 0, 6]]
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    main([*sources, "--per-task", "--plot", str(plot)])
    groups = [line.split(" | ")[2] for line in capsys.readouterr().out.splitlines()[2:8]]
    paper_order = ["disassembly", "disassembly", "T1 tight shaft", "T1 tight shaft"]
    assert groups == [*paper_order, "T2 press clip", "T2 press clip"]
    with pytest.raises(ValueError, match="dp3"):
        main([*sources, "--methods", "tacvla", "dp3"])
