"""`tacvla seeds`: methods compared across training seeds, the training seed as the unit.

    tacvla seeds results/full results/full_seed1 results/full_seed2 --plot seeds.png

Each source is one training seed's evaluation (an `episodes.jsonl` or a folder holding one:
a benchmark's `results/<profile>/`), labelled `seed0, seed1, ...` in the order given unless
`LABEL=PATH` names it; every source must have rolled out the same evaluation seeds for the
comparison to pair them. Tasks are pooled by kind (the four disassembly tasks, in-box
picking; `--per-task` adds each task of a kind that has several).

Why a separate command: `tacvla compare` tests episodes, which measures a *model* (the
100-seed cells of stop 41 pinned the seed-0 models to p = 2e-6) but not a *recipe*: two
trainings of one method differed by as much as two methods did (`results/full_seed1/`).
Two tests, reported side by side:

- pooled McNemar: every (training seed, task, evaluation seed) pair as one paired episode.
  The training seeds are treated as fixed; it asks about these models, all together.
- sign flip: the per-seed differences in successes, a_s - b_s, with the training seed as
  the unit: under "no difference between the recipes" each difference is as likely to have
  either sign, so the p-value is the share of the 2^n sign patterns whose |sum| is at least
  the observed one (exact). Its smallest attainable value is 2 / 2^n: 0.25 at three seeds,
  0.031 at six. It asks about the recipes, and needs seeds, not episodes.

And per method, whether one success rate could have produced every training seed's count
(`one_rate_exact`): a small p says the spread between trainings is more than the
evaluation episodes draw by chance.
"""

from __future__ import annotations

import itertools
import sys
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import tyro

from tacvla.evaluate.compare import episodes_file
from tacvla.evaluate.report import CONDITION_LABELS, method_label, read_records
from tacvla.evaluate.significance import mcnemar_exact, one_rate_exact
from tacvla.provenance import write_result_json
from tacvla.task_facts import TASK_FACTS

# (method, condition, group) -> training seed label -> (task, evaluation seed) -> success
Outcomes = dict[tuple[str, str, str], dict[str, dict[tuple[str, int], bool]]]


@dataclass(frozen=True)
class SeedsArgs:
    """Methods compared across training seeds, with the training seed as the unit."""

    sources: tyro.conf.Positional[tuple[str, ...]]
    """`[LABEL=]PATH`, one per training seed: an episodes.jsonl or a folder holding one."""
    methods: tuple[str, ...] | None = None
    """Methods to compare, in this order (default: those every source holds)."""
    per_task: bool = False
    """Also compare each task alone, beside the pools by task kind."""
    json: Path | None = None
    plot: Path | None = None
    """A PNG: each method's success rate per training seed, one line per seed."""


@dataclass(frozen=True)
class MethodAcrossSeeds:
    method: str
    condition: str
    group: str
    seeds: list[str]
    successes: list[int]
    episodes: list[int]
    one_rate_p: float | None  # could one rate have produced every seed's count?


@dataclass(frozen=True)
class SeedComparison:
    a: str
    b: str
    condition: str
    group: str
    seeds: list[str]
    differences: list[int]  # per training seed, a's successes minus b's on the paired episodes
    sign_flip_p: float
    smallest_attainable_p: float  # 2 / 2^n over n training seeds
    paired_episodes: int
    only_a: int
    only_b: int
    mcnemar_p: float


def sign_flip_exact(differences: Sequence[int]) -> float:
    """Two-sided exact p-value of the sign-flip (paired permutation) test: the share of the
    2^n sign patterns of `differences` whose |sum| is at least the observed |sum|."""
    if not differences:
        raise ValueError("expected at least one difference")
    if len(differences) > 20:
        raise ValueError(f"at most 20 differences (2^n patterns), got {len(differences)}")
    observed = abs(sum(differences))
    patterns = itertools.product((1, -1), repeat=len(differences))
    extreme = sum(
        abs(sum(s * d for s, d in zip(signs, differences, strict=True))) >= observed
        for signs in patterns
    )
    return extreme / 2 ** len(differences)


def _label_sources(sources: Sequence[str]) -> list[tuple[str, Path]]:
    labelled = []
    for i, source in enumerate(sources):
        label, named, path = source.partition("=")
        labelled.append((label, Path(path)) if named else (f"seed{i}", Path(source)))
    labels = [label for label, _ in labelled]
    if len(set(labels)) != len(labels):
        raise ValueError(f"two sources share a label: {labels}")
    return labelled


def load_outcomes(sources: Sequence[str], per_task: bool = False) -> Outcomes:
    """Success per (task, evaluation seed) for every method, condition, task group and
    training seed. A seed recorded twice in one source (a resumed run) counts once.
    `per_task`: each task of a kind with several tasks is also a group of its own."""
    if len(sources) < 2:
        raise ValueError(f"name at least two training seeds' evaluations, got {len(sources)}")
    tasks_of_kind: Counter[str] = Counter(facts.kind for facts in TASK_FACTS.values())
    outcomes: Outcomes = {}
    for label, path in _label_sources(sources):
        records = read_records(episodes_file(path))
        if not records:
            raise ValueError(f"{path}: no complete episode records")
        for record in records:
            kind = TASK_FACTS[record.task].kind if record.task in TASK_FACTS else record.task
            # a task alone, unless it is its kind's only task (in-box picking): the same cells
            alone = per_task and record.task != kind and tasks_of_kind[kind] > 1
            groups = [kind] + ([record.task] if alone else [])
            for group in groups:
                by_seed = outcomes.setdefault((record.method, record.condition, group), {})
                by_seed.setdefault(label, {})[(record.task, record.seed)] = record.success
    return outcomes


def _complete(outcomes: Outcomes, seeds: Sequence[str]) -> Outcomes:
    """The cells every training seed evaluated."""
    return {key: by_seed for key, by_seed in outcomes.items() if set(seeds) <= by_seed.keys()}


def across_seeds(outcomes: Outcomes, seeds: Sequence[str]) -> list[MethodAcrossSeeds]:
    rows = []
    for (method, condition, group), by_seed in _complete(outcomes, seeds).items():
        counts = [(sum(by_seed[s].values()), len(by_seed[s])) for s in seeds]
        try:
            p = one_rate_exact(counts)
        except ValueError:  # too many tables to enumerate
            p = None
        rows.append(
            MethodAcrossSeeds(
                method=method,
                condition=condition,
                group=group,
                seeds=list(seeds),
                successes=[k for k, _ in counts],
                episodes=[n for _, n in counts],
                one_rate_p=p,
            )
        )
    return rows


def compare_methods(
    outcomes: Outcomes, seeds: Sequence[str], methods: Sequence[str]
) -> list[SeedComparison]:
    """Every pair of `methods` in every condition and group all training seeds evaluated."""
    complete = _complete(outcomes, seeds)
    cells = sorted({(c, g) for (_, c, g) in complete}, key=lambda cg: (_group_order(cg[1]), cg[0]))
    comparisons = []
    for condition, group in cells:
        for a, b in itertools.combinations(methods, 2):
            if (a, condition, group) not in complete or (b, condition, group) not in complete:
                continue
            differences, only_a, only_b, paired = [], 0, 0, 0
            for seed in seeds:
                a_runs = complete[(a, condition, group)][seed]
                b_runs = complete[(b, condition, group)][seed]
                shared = a_runs.keys() & b_runs.keys()
                a_wins = sum(a_runs[e] and not b_runs[e] for e in shared)
                b_wins = sum(b_runs[e] and not a_runs[e] for e in shared)
                differences.append(a_wins - b_wins)
                only_a, only_b, paired = only_a + a_wins, only_b + b_wins, paired + len(shared)
            comparisons.append(
                SeedComparison(
                    a=a,
                    b=b,
                    condition=condition,
                    group=group,
                    seeds=list(seeds),
                    differences=differences,
                    sign_flip_p=sign_flip_exact(differences),
                    smallest_attainable_p=2 / 2 ** len(seeds),
                    paired_episodes=paired,
                    only_a=only_a,
                    only_b=only_b,
                    mcnemar_p=mcnemar_exact(only_a, only_b),
                )
            )
    return comparisons


def _group_order(group: str) -> tuple[int, int]:
    """The paper's order: the kinds of task (disassembly, in-box picking), then each task
    (T1-T4); a group no task names last."""
    kinds = list(dict.fromkeys(facts.kind for facts in TASK_FACTS.values()))
    if group in kinds:
        return (0, kinds.index(group))
    if group in TASK_FACTS:
        return (1, list(TASK_FACTS).index(group))
    return (2, 0)


def _group_label(group: str) -> str:
    """A task's label; a kind of task by its one task's label, or its name ("disassembly")."""
    of_kind = [facts.label for facts in TASK_FACTS.values() if facts.kind == group]
    if group in TASK_FACTS:
        return TASK_FACTS[group].label
    return of_kind[0] if len(of_kind) == 1 else group


def _p(value: float | None) -> str:
    if value is None:
        return "-"
    return f"{value:.2g}" if value < 0.01 else f"{value:.3f}"


def format_tables(rows: Sequence[MethodAcrossSeeds], comparisons: Sequence[SeedComparison]) -> str:
    seeds = rows[0].seeds if rows else []
    lines = [
        f"| method | condition | tasks | {' | '.join(seeds)} | mean | one rate for all seeds, p |",
        "|---" * (len(seeds) + 5) + "|",
    ]
    for r in rows:
        counts = " | ".join(f"{k}/{n}" for k, n in zip(r.successes, r.episodes, strict=True))
        mean = sum(r.successes) / sum(r.episodes)
        lines.append(
            f"| {method_label(r.method)} | {CONDITION_LABELS.get(r.condition, r.condition)}"
            f" | {_group_label(r.group)} | {counts} | {100 * mean:.1f}% | {_p(r.one_rate_p)} |"
        )
    if comparisons:
        lines += [
            "",
            "| a | b | condition | tasks | a - b per seed | sign flip p (smallest possible)"
            " | paired episodes | a only | b only | pooled McNemar p |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for c in comparisons:
            lines.append(
                f"| {method_label(c.a)} | {method_label(c.b)}"
                f" | {CONDITION_LABELS.get(c.condition, c.condition)} | {_group_label(c.group)}"
                f" | {', '.join(f'{d:+d}' for d in c.differences)}"
                f" | {_p(c.sign_flip_p)} ({_p(c.smallest_attainable_p)}) | {c.paired_episodes}"
                f" | {c.only_a} | {c.only_b} | {_p(c.mcnemar_p)} |"
            )
    return "\n".join(lines)


def plot_seeds(rows: Sequence[MethodAcrossSeeds], methods: Sequence[str], path: Path) -> Path:
    """One panel per (task group, condition), four to a row: each method's success rate per
    training seed, a line joining one seed's methods (the paired comparison), the mean as a
    bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = sorted(
        {(r.group, r.condition) for r in rows}, key=lambda gc: (_group_order(gc[0]), gc[1])
    )
    by_key = {(r.method, r.condition, r.group): r for r in rows}
    columns = min(4, len(panels))
    panel_rows = -(-len(panels) // columns)
    fig, axes = plt.subplots(
        panel_rows, columns, figsize=(3.4 * columns, 3.8 * panel_rows), squeeze=False
    )
    colours = plt.get_cmap("tab10")
    for ax in axes.flat[len(panels) :]:
        ax.set_visible(False)
    for ax, (group, condition) in zip(axes.flat, panels, strict=False):  # the rest: hidden
        present = [m for m in methods if (m, condition, group) in by_key]
        cells = [by_key[(m, condition, group)] for m in present]
        means = [100 * sum(c.successes) / sum(c.episodes) for c in cells]
        ax.bar(range(len(cells)), means, 0.6, color="0.85")
        for s, seed in enumerate(cells[0].seeds):
            rates = [100 * c.successes[s] / c.episodes[s] for c in cells]
            ax.plot(range(len(cells)), rates, "o-", color=colours(s), label=seed, alpha=0.8)
        ax.set_xticks(range(len(cells)), [method_label(m) for m in present])
        ax.tick_params(axis="x", labelrotation=25, labelsize=7)
        for tick in ax.get_xticklabels():
            tick.set_horizontalalignment("right")
        condition_label = CONDITION_LABELS.get(condition, condition)
        ax.set_title(f"{_group_label(group)},\n{condition_label}", fontsize=9)
        ax.set_ylim(0, 100)
        ax.grid(axis="y", alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("success rate (%), bar: mean")
    axes.flat[len(panels) - 1].legend(fontsize=7, title="training seed", title_fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> None:
    args = tyro.cli(SeedsArgs, args=sys.argv[1:] if argv is None else argv)
    outcomes = load_outcomes(args.sources, args.per_task)
    seeds = [label for label, _ in _label_sources(args.sources)]
    complete = _complete(outcomes, seeds)
    held = list(dict.fromkeys(method for method, _, _ in complete))
    methods = list(args.methods) if args.methods is not None else held
    missing = [m for m in methods if m not in held]
    if missing:
        raise ValueError(f"no source-complete cells for {missing}; every seed holds {held}")
    rows = [r for r in across_seeds(outcomes, seeds) if r.method in methods]
    rows.sort(key=lambda r: (_group_order(r.group), r.condition, methods.index(r.method)))
    comparisons = compare_methods(outcomes, seeds, methods)
    print(format_tables(rows, comparisons))
    if args.plot is not None:
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        print(f"wrote {plot_seeds(rows, methods, args.plot)}")
    if args.json is not None:
        result = {
            "sources": list(args.sources),
            "methods": [asdict(r) for r in rows],
            "comparisons": [asdict(c) for c in comparisons],
        }
        print(f"wrote {write_result_json(args.json, result)}")
