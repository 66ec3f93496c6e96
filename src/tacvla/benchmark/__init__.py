"""`tacvla benchmark --profile quick|full|micro`: collect demonstrations, train every method,
evaluate every cell and write the paper's tables to `results/<profile>/`.

Stages (each cached under `cache/benchmark/<profile>/`, resumable after a kill):
    collect   one LeRobot v3 dataset per task (scripted expert, demo seeds from DEMO_SEED_START);
              `tacvla.data.collect` resumes mid-way by itself; plus a few held-out
              demonstrations per task (seeds from VALIDATION_SEED_START), never trained on
    train     one model per method over all tasks (protocol `multi_task`), or one per method
              and task (`per_task`, the paper's protocol); the loop resumes from its checkpoint
    eval      every (method, task, condition) cell on eval seeds from EVAL_SEED_START (disjoint
              from the demos); resumes per episode from `episodes.jsonl`
    fit       each trained policy's open-loop action error per task on its training
              demonstrations and on the held-out ones (`tacvla.evaluate.open_loop`): whether
              a failure is underfitting, failing to generalize, or drift
    report    Table I (all methods, nominal), Table II (the ablation), the block-camera table and
              figure, the human-disturbance recovery rate, the fit table, `summary.json` and
              every episode record (`episodes.jsonl`)
    merge     (`--merge REPORT ...`, instead of the stages) one report from the reports of
              partial runs, each cell, fit and stage commit from the report that ran it
A stage is skipped when its done-marker exists. Every method gets the same datasets, steps
and batch size; only the ablated part differs. No setting is tuned on evaluation seeds.
Each done-marker records the commit (`-dirty` for uncommitted code) its stage finished at,
and `stage_commits.json` every commit a stage ran at; the report lists them and says when
they differ, and `--require-clean` refuses to mix them. Markers written before this was
recorded still resume (reported as "commit not recorded").
"""

from tacvla.benchmark.cli import BenchmarkArgs, main
from tacvla.benchmark.costs import format_plan
from tacvla.benchmark.merge import merge_reports
from tacvla.benchmark.profiles import MODEL_OVERRIDES, PROFILES, Profile
from tacvla.benchmark.report import write_results
from tacvla.benchmark.stages import run_benchmark

__all__ = [
    "MODEL_OVERRIDES",
    "PROFILES",
    "BenchmarkArgs",
    "Profile",
    "format_plan",
    "main",
    "merge_reports",
    "run_benchmark",
    "write_results",
]
