"""Exact tests for "is policy A's success rate different from policy B's?".

At 20 episodes per cell, differences of 5-7 successes are common between two training runs
of one recipe, so a table of rates says little without a test. The tests are exact
(integer arithmetic over binomial coefficients: no normal approximation, no SciPy):

- `fisher_exact`: two independent samples (k1 of n1 against k2 of n2), two-sided, as
  SciPy's `fisher_exact` computes it: the probability, under equal rates and the observed
  margins, of every table no more probable than the observed one.
- `mcnemar_exact`: the same episode seeds rolled out by both policies; only the seeds on
  which they disagree carry information, and under equal rates each disagreement falls
  either way with probability 1/2 (a two-sided exact binomial test). Pairing removes the
  seeds' own difficulty from the comparison, so it can find a difference Fisher's test on
  the same episodes cannot.
- `one_rate_exact`: k independent samples at once (the Freeman-Halton extension of Fisher's
  test to a 2 x k table): could one success rate have produced every cell? The question
  behind "is the spread between training seeds of one recipe more than what 20 episodes
  draw by chance?". For two cells it is `fisher_exact`.
"""

from __future__ import annotations

from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import accumulate
from math import comb, prod


def _check(successes: int, trials: int) -> None:
    if trials <= 0 or not 0 <= successes <= trials:
        raise ValueError(f"expected 0 <= successes <= trials, trials > 0; got {successes}/{trials}")


def fisher_exact(successes_a: int, trials_a: int, successes_b: int, trials_b: int) -> float:
    """Two-sided p-value of Fisher's exact test on [[k_a, n_a - k_a], [k_b, n_b - k_b]]."""
    _check(successes_a, trials_a)
    _check(successes_b, trials_b)
    total = successes_a + successes_b

    def weight(x: int) -> int:  # hypergeometric probability of k_a = x, times comb(n, total)
        return comb(trials_a, x) * comb(trials_b, total - x)

    observed = weight(successes_a)
    tables = range(max(0, total - trials_b), min(trials_a, total) + 1)
    extreme = sum(w for w in map(weight, tables) if w <= observed)
    return min(1.0, extreme / comb(trials_a + trials_b, total))


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact p-value for paired outcomes: `only_a` seeds solved by A and not by B,
    `only_b` the reverse (seeds both or neither solved do not enter). 1.0 when they never
    disagree."""
    if only_a < 0 or only_b < 0:
        raise ValueError(f"expected counts >= 0, got {only_a} and {only_b}")
    disagreements = only_a + only_b
    if disagreements == 0:
        return 1.0
    tail = sum(comb(disagreements, i) for i in range(min(only_a, only_b) + 1))
    return min(1.0, 2 * tail / 2**disagreements)


def one_rate_exact(cells: Sequence[tuple[int, int]], max_tables: int = 2_000_000) -> float:
    """Two-sided p-value of the Freeman-Halton exact test on the 2 x k table of `cells`, each
    (successes, trials): under one success rate and the observed margins, the probability of
    every table no more probable than the observed one.

    Exact in integers, by meeting in the middle: the fillings of the first half of the cells
    and of the second are listed apart, by their successes, and each first-half filling is
    joined with the second-half fillings that complete the total and keep the product of
    weights at most the observed one (a binary search in their sorted weights). So five
    training seeds of 80 episodes cost two lists of 81^2 and 81^3 fillings, not 81^5.
    Refuses a half with more than `max_tables` fillings rather than run for minutes."""
    if len(cells) < 2:
        raise ValueError(f"expected at least two cells, got {len(cells)}")
    for k, n in cells:
        _check(k, n)
    sizes = [n for _, n in cells]
    total = sum(k for k, _ in cells)
    observed = prod(comb(n, k) for k, n in cells)
    half = len(sizes) // 2
    first = _fillings(sizes[:half], total, max_tables)
    second = _fillings(sizes[half:], total, max_tables)
    extreme = 0
    for successes, weights in first.items():
        if total - successes not in second:
            continue
        others = second[total - successes]
        for weight in weights.weights:
            # Second-half weights w with weight * w <= observed: w <= observed // weight.
            extreme += weight * others.prefix[bisect_right(others.weights, observed // weight)]
    return min(1.0, extreme / comb(sum(sizes), total))


@dataclass(frozen=True)
class _Weights:
    weights: list[int]  # sorted
    prefix: list[int]  # prefix[i]: the sum of the first i weights


def _fillings(sizes: Sequence[int], total: int, max_tables: int) -> dict[int, _Weights]:
    # Every filling of cells of these sizes with at most `total` successes: successes -> the
    # fillings' weights (the product of the cells' binomial coefficients).
    by_total: dict[int, list[int]] = {0: [1]}
    for n in sizes:
        if sum(map(len, by_total.values())) * (n + 1) > max_tables:  # before building them
            raise ValueError(f"more than {max_tables} tables to enumerate; too large to test")
        grown: dict[int, list[int]] = {}
        for successes, weights in by_total.items():
            for k in range(min(n, total - successes) + 1):
                c = comb(n, k)
                grown.setdefault(successes + k, []).extend(w * c for w in weights)
        by_total = grown
    sorted_weights = {s: sorted(w) for s, w in by_total.items()}
    return {s: _Weights(w, [0, *accumulate(w)]) for s, w in sorted_weights.items()}
