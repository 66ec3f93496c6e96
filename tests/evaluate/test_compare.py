"""`tacvla compare` and its exact tests, against textbook values."""

from __future__ import annotations

import itertools
import json
import math
import random

import pytest

from tacvla.evaluate.compare import compare, load_outcomes, main, one_rate
from tacvla.evaluate.report import append_record
from tacvla.evaluate.rollout import EpisodeRecord
from tacvla.evaluate.significance import fisher_exact, mcnemar_exact, one_rate_exact


def test_fisher_exact_matches_textbook_values():
    # Fisher's tea tasting, [[3, 1], [1, 3]]: p = 34/70.
    assert fisher_exact(3, 4, 1, 4) == pytest.approx(34 / 70)
    # Wikipedia's dieting example, [[1, 9], [11, 3]] by sex: two-sided p = 0.002759.
    assert fisher_exact(1, 12, 9, 12) == pytest.approx(0.002759, abs=5e-7)
    # Only the two most extreme tables are as improbable as 20/20 against 0/20.
    assert fisher_exact(20, 20, 0, 20) == pytest.approx(2 / math.comb(40, 20))
    assert fisher_exact(7, 20, 7, 20) == 1.0
    assert fisher_exact(15, 20, 8, 20) == fisher_exact(8, 20, 15, 20)


def test_mcnemar_exact_is_a_binomial_test_on_the_disagreements():
    assert mcnemar_exact(1, 9) == pytest.approx(2 * (1 + 10) / 2**10)
    assert mcnemar_exact(9, 1) == mcnemar_exact(1, 9)
    assert mcnemar_exact(3, 3) == 1.0
    assert mcnemar_exact(0, 0) == 1.0


def _one_rate_by_brute_force(cells):
    # Every filling of the k cells with the observed total, over the whole grid.
    total, trials = sum(k for k, _ in cells), [n for _, n in cells]

    def weight(ks):
        return math.prod(math.comb(n, k) for k, n in zip(ks, trials, strict=True))

    observed = weight([k for k, _ in cells])
    grid = itertools.product(*(range(n + 1) for n in trials))
    extreme = sum(weight(ks) for ks in grid if sum(ks) == total and weight(ks) <= observed)
    return extreme / math.comb(sum(trials), total)


@pytest.mark.parametrize(
    "cells",
    [
        [(4, 20), (1, 20), (1, 20)],
        [(6, 20), (0, 20), (6, 20)],
        [(3, 5), (0, 7), (2, 4), (5, 6)],
        [(2, 4), (0, 5), (3, 3), (1, 6), (4, 5)],
    ],
)
def test_one_rate_exact_sums_every_table_no_more_probable_than_the_observed(cells):
    assert one_rate_exact(cells) == pytest.approx(_one_rate_by_brute_force(cells), rel=1e-12)


def test_one_rate_exact_takes_five_training_seeds_of_80_episodes_in_any_order():
    # 81^5 fillings by brute force; the halves meet at 81^2 and 81^3. Reordering the cells
    # splits them into other halves and must not change p.
    cells = [(51, 80), (48, 80), (26, 80), (36, 80), (39, 80)]
    p = one_rate_exact(cells)
    assert 1e-4 < p < 1e-3
    assert one_rate_exact(cells[::-1]) == pytest.approx(p, rel=1e-12)
    assert one_rate_exact([cells[2], cells[0], cells[4], cells[1], cells[3]]) == pytest.approx(
        p, rel=1e-12
    )


@pytest.mark.timeout(10)
def test_one_rate_exact_refuses_a_too_large_half_before_listing_it():
    # Eight cells of 100: a half is 101^4 = 1e8 fillings; listing them first would take
    # minutes and gigabytes.
    with pytest.raises(ValueError, match="too large"):
        one_rate_exact([(50, 100)] * 8)


def test_one_rate_exact_is_fishers_test_for_two_cells_and_one_for_equal_cells():
    assert one_rate_exact([(1, 12), (9, 12)]) == pytest.approx(fisher_exact(1, 12, 9, 12))
    assert one_rate_exact([(27, 40), (9, 40)]) == pytest.approx(fisher_exact(27, 40, 9, 40))
    assert one_rate_exact([(5, 20)] * 4) == 1.0
    with pytest.raises(ValueError, match="at least two"):
        one_rate_exact([(5, 20)])
    with pytest.raises(ValueError, match="too large"):
        one_rate_exact([(50, 100)] * 6, max_tables=1000)


@pytest.mark.parametrize("bad", [(-1, 20), (21, 20), (0, 0)])
def test_counts_outside_their_range_are_refused(bad):
    with pytest.raises(ValueError, match="successes"):
        fisher_exact(*bad, 3, 20)


def _write(path, method, outcomes, task="in_box", condition="nominal"):
    seeds = list(outcomes)
    random.Random(0).shuffle(seeds)  # a pool finishes episodes out of order
    for seed in seeds:
        record = EpisodeRecord(method, task, condition, seed, outcomes[seed], 10, None, 0, 0.1)
        append_record(path / "episodes.jsonl", record)
    return path


def test_paired_seeds_find_what_independent_samples_miss(tmp_path):
    # 40 shared seeds: both solve the same 20, and a also solves 8 that b fails.
    seeds = range(1_000_000, 1_000_040)
    a = {s: s < 1_000_028 for s in seeds}
    b = {s: s < 1_000_020 for s in seeds}
    _write(tmp_path / "a", "tacvla", a)
    _write(tmp_path / "b", "no_tactile", b)
    outcomes = load_outcomes((str(tmp_path / "a"), str(tmp_path / "b")))
    (c,) = compare(outcomes)
    assert (c.a, c.b, c.successes_a, c.successes_b) == ("tacvla", "no_tactile", 28, 20)
    assert (c.paired_seeds, c.only_a, c.only_b) == (40, 8, 0)
    assert c.fisher_p > 0.05  # 28 vs 20 of 40 as independent samples
    assert c.mcnemar_p == pytest.approx(2 / 2**8)  # 8 of 8 disagreements one way


def test_first_keeps_the_lowest_seeds_and_labels_name_sources(tmp_path, capsys):
    seeds = range(1_000_000, 1_000_100)
    _write(tmp_path / "s0", "tacvla", {s: s % 2 == 0 for s in seeds})
    _write(tmp_path / "s1", "tacvla", {s: s < 1_000_010 for s in seeds})
    with pytest.raises(ValueError, match="two sources"):
        load_outcomes((str(tmp_path / "s0"), str(tmp_path / "s1")))
    out = tmp_path / "compare.json"
    main(
        [
            f"seed0={tmp_path / 's0'}",
            f"seed1={tmp_path / 's1'}",
            "--first",
            "20",
            "--json",
            str(out),
        ]
    )
    printed = capsys.readouterr().out
    assert "| seed0 | in_box | nominal | 10/20 |" in printed
    assert "| seed1 | in_box | nominal | 10/20 |" in printed
    result = json.loads(out.read_text())
    (c,) = result["comparisons"]
    assert (c["paired_seeds"], c["only_a"], c["only_b"]) == (20, 5, 5)
    assert result["cells"][1]["solved_seeds"] == list(range(1_000_000, 1_000_010))
    assert "commit" in result["provenance"]


def test_cells_of_other_tasks_or_conditions_are_not_compared(tmp_path):
    _write(tmp_path / "a", "tacvla", {1: True, 2: False})
    _write(tmp_path / "b", "tacvla", {1: True, 2: True}, condition="block_camera")
    _write(tmp_path / "c", "dp", {1: False, 2: False}, task="slide_pull")
    sources = tuple(str(tmp_path / name) for name in "abc")
    assert compare(load_outcomes(sources)) == []


def test_bad_sources_say_what_is_wrong(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no episodes\.jsonl"):
        load_outcomes((str(tmp_path / "missing"),))
    _write(tmp_path / "mixed", "tacvla", {1: True})
    _write(tmp_path / "mixed", "no_tactile", {1: False})
    with pytest.raises(ValueError, match="names one method"):
        load_outcomes((f"x={tmp_path / 'mixed'}",))


def test_three_training_seeds_of_one_recipe_are_tested_for_one_rate(tmp_path, capsys):
    seeds = range(2_000_000, 2_000_020)
    for name, solved in (("s0", 4), ("s1", 1), ("s2", 1)):
        _write(tmp_path / name, "tacvla", {s: s < 2_000_000 + solved for s in seeds})
    _write(tmp_path / "other", "tacvla", {s: True for s in seeds}, task="slide_pull")
    sources = [f"{name}={tmp_path / name}" for name in ("s0", "s1", "s2", "other")]
    outcomes = load_outcomes(tuple(sources))
    (test,) = one_rate(outcomes)  # slide_pull has one cell: nothing to test there
    assert (test.task, test.labels, test.successes) == ("in_box", ["s0", "s1", "s2"], [4, 1, 1])
    assert test.p == pytest.approx(_one_rate_by_brute_force([(4, 20), (1, 20), (1, 20)]))
    out = tmp_path / "compare.json"
    main([*sources, "--json", str(out)])
    assert (
        f"| in_box | nominal | s0, s1, s2 | 4/20, 1/20, 1/20 | {test.p:.3f} |"
        in capsys.readouterr().out
    )
    assert json.loads(out.read_text())["one_rate"][0]["successes"] == [4, 1, 1]
