"""Wall time of the README's first command, `tacvla benchmark --profile quick`, for this
checkout and a baseline commit, run alternately in one session.

    python benchmarks/quick_profile_time.py --baseline 93df202 --rounds 2 \\
        --json results/bench/quick_profile_time.json

Each run starts from an empty cache (as from a fresh clone: it collects, trains, evaluates,
fits and reports) in a temporary folder; the baseline runs its own `src/` (`git archive`,
the repository is untouched). Rounds alternate baseline and this checkout, so that load from
other processes hits both alike. The table gives each run's wall time and its stage ledger
(`stage_seconds.json`) summed by stage kind; stages that ran side by side in a worker pool
each count, so the kinds may sum to more than the wall time. Time it on a quiet machine.
"""

from __future__ import annotations

import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import tyro

from tacvla.model.bench import extract_source, repository_root
from tacvla.provenance import write_result_json

KINDS = ("collect", "validation", "train", "eval", "fit")


@dataclasses.dataclass(frozen=True)
class Args:
    baseline: str
    """Commit to compare against."""
    rounds: int = 2
    json: str | None = None
    """Write the runs and the ratio here (with provenance)."""


def run_quick(src: Path, workdir: Path) -> dict[str, float]:
    """One `tacvla benchmark --profile quick` from an empty cache under `workdir`, with the
    package at `src`: {"wall": seconds, KIND: ledger seconds per stage kind}."""
    environment = {**os.environ, "PYTHONPATH": str(src)}
    command = [sys.executable, "-c", "from tacvla.cli import main; main()", "benchmark"]
    command += ["--profile", "quick", "--cache-dir", "cache", "--results-dir", "results"]
    started = time.perf_counter()
    subprocess.run(command, cwd=workdir, env=environment, check=True, capture_output=True)
    wall = time.perf_counter() - started
    ledger = json.loads((workdir / "cache" / "quick" / "stage_seconds.json").read_text())
    kinds: dict[str, float] = defaultdict(float)
    for stage, seconds in ledger.items():
        kinds[stage.split("/")[0]] += seconds
    return {"wall": round(wall, 1), **{k: round(kinds[k], 1) for k in KINDS}}


def main(args: Args) -> None:
    if args.rounds < 1:
        raise SystemExit(f"--rounds must be >= 1, got {args.rounds}")
    runs: list[dict[str, object]] = []
    with tempfile.TemporaryDirectory(prefix="quick_profile_time_") as tmp:
        sources = {
            "baseline": extract_source(args.baseline, Path(tmp) / "baseline"),
            "this checkout": repository_root() / "src",
        }
        for round_index in range(args.rounds):
            for version, src in sources.items():
                workdir = Path(tmp) / f"{version.replace(' ', '_')}_{round_index}"
                workdir.mkdir()
                row = run_quick(src, workdir)
                runs.append({"version": version, "round": round_index, **row})
                print(f"round {round_index} {version}: {row['wall']} s", flush=True)
    header = "| version | round | wall s | " + " | ".join(KINDS) + " |"
    lines = [header, "|" + "---|" * (3 + len(KINDS))]
    for run in runs:
        cells = [str(run["version"]), str(run["round"]), str(run["wall"])]
        lines.append("| " + " | ".join(cells + [str(run[k]) for k in KINDS]) + " |")
    walls = {v: [float(r["wall"]) for r in runs if r["version"] == v] for v in sources}  # type: ignore[arg-type]
    ratios = [b / c for b, c in zip(walls["baseline"], walls["this checkout"], strict=True)]
    lines.append("")
    lines.append(
        f"baseline / this checkout, median wall: {statistics.median(walls['baseline']):.0f} s / "
        f"{statistics.median(walls['this checkout']):.0f} s = "
        f"{statistics.median(walls['baseline']) / statistics.median(walls['this checkout']):.2f}x"
        f" (per round: {', '.join(f'{r:.2f}' for r in ratios)})"
    )
    print("\n".join(lines))
    if args.json:
        write_result_json(
            args.json,
            {"baseline": args.baseline, "runs": runs, "ratios_per_round": ratios},
        )


if __name__ == "__main__":
    main(tyro.cli(Args))
