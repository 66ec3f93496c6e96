import dataclasses
import importlib.util
import json
import shutil
import subprocess
from pathlib import Path

import pytest

from tacvla.benchmark import PROFILES, format_plan, merge_reports, run_benchmark, write_results
from tacvla.benchmark.profiles import TACVLA_FAMILY
from tacvla.evaluate.report import append_record
from tacvla.evaluate.rollout import EpisodeRecord

TASKS = {"tight_shaft", "press_clip", "shaft_rotation", "slide_pull", "in_box"}
CONDITIONS = {"nominal", "block_camera", "human_disturbance", "dim_light"}
METHODS = {"tacvla", "no_gating", "no_tactile", "diffusion_policy", "dp3"}


def _check_summary(summary: dict, profile: str):
    keys = {"profile", "commit", "command", "wall_s", "cells", "stage_commits", "fits"}
    assert set(summary) == keys
    assert summary["profile"] == profile
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True)
    assert summary["commit"].removesuffix("-dirty") == head.stdout.strip()
    for cell in summary["cells"]:
        assert set(cell) == {"method", "task", "condition", "successes", "episodes"}
        assert cell["method"] in METHODS and cell["task"] in TASKS
        assert cell["condition"] in CONDITIONS
        assert 0 <= cell["successes"] <= cell["episodes"]


def test_profiles_plan_the_papers_cells():
    full = PROFILES["full_flow"]
    cells = full.cells()
    assert len(cells) == 5 + 4 + 1
    assert ("in_box", "block_camera") not in cells and ("in_box", "human_disturbance") in cells
    assert (full.demos_per_task, full.episodes) == (50, 20)
    plan = format_plan(full, {"train/tacvla/batch32": 0.5}, [])
    assert "dp3" in plan and "estimated total" in plan


def test_the_plan_evaluates_on_every_core_at_the_measured_pool_cost():
    from tacvla.benchmark.costs import pool_key
    from tacvla.threads import available_cores

    full = dataclasses.replace(PROFILES["full_flow"], methods=("tacvla",))
    cores = available_cores()
    assert f"evaluation in {cores} worker process" in format_plan(full, {}, [])
    two = dataclasses.replace(full, eval_workers=2)
    single = {"eval_step/tacvla": 0.02, "eval_step/tacvla_graded": 2.0}  # another method's
    estimated = format_plan(two, single, [])
    measured = format_plan(two, {**single, pool_key("tacvla", 2): 0.01}, [])
    # 10 cells x 20 episodes x 150 steps: 0.01 s per step of the pool is 5.0 min; one
    # worker's 0.02 s over a pool of two is more than that (the pool is not free).
    assert "eval 10 cells x 20 ~5.0 min" in measured
    minutes = float(estimated.split("eval 10 cells x 20 ~")[1].split(" min")[0])
    assert 5.0 < minutes < 10.0


def test_the_plan_counts_held_out_demos_training_set_up_and_fits_in_the_pool():
    costs = {f"collect/{task}": 4.0 for task in TASKS}
    costs |= {"train/tacvla/batch8": 0.0, "train_setup/tacvla": 30.0, "fit_frame/tacvla": 0.75}
    costs |= {"train_setup/tacvla_graded": 600.0, "fit_frame/tacvla_graded": 60.0}  # not ours
    quick = dataclasses.replace(PROFILES["quick"], methods=("tacvla",), eval_workers=1)
    # 5 tasks x (2 + 1) demos x 4 s; 20 steps at no cost + 30 s set-up; 5 x 2 x 8 frames
    # x 0.75 s: one minute each, then two at a time in a pool of two.
    serial = format_plan(quick, costs, [])
    assert "collect  5 x 2 demos + 1 held out ~1.0 min" in serial
    assert "train 1 x 20 steps ~0.5 min" in serial and "fit ~1.0 min" in serial
    pooled = format_plan(dataclasses.replace(quick, eval_workers=2), costs, [])
    assert "held out ~0.5 min" in pooled and "fit ~0.5 min" in pooled


def test_task_and_method_overrides_shape_the_plan(capsys):
    from tacvla.benchmark import main

    main(["--profile", "full", "--tasks", "in_box", "--methods", "tacvla", "--plan-only"])
    plan = capsys.readouterr().out
    assert "tasks in_box\n" in plan and "tacvla " in plan and "dp3" not in plan
    with pytest.raises(SystemExit, match="unknown task ids \\['in_bx'\\]"):
        main(["--profile", "full", "--tasks", "in_bx", "--plan-only"])


def test_a_cache_refuses_other_settings_but_shares_per_task_subsets(tmp_path):
    from tacvla.benchmark.cache import check_cache

    per_task = PROFILES["full_flow"]
    assert per_task.protocol == "per_task"
    multi = dataclasses.replace(per_task, protocol="multi_task")
    check_cache(multi, tmp_path / "multi")
    check_cache(dataclasses.replace(multi, methods=("tacvla",), eval_workers=2), tmp_path / "multi")
    with pytest.raises(SystemExit, match="different `full_flow` configuration"):
        check_cache(dataclasses.replace(multi, tasks=("in_box",)), tmp_path / "multi")
    check_cache(dataclasses.replace(per_task, tasks=("in_box",)), tmp_path / "per_task")
    check_cache(dataclasses.replace(per_task, tasks=("tight_shaft",)), tmp_path / "per_task")
    with pytest.raises(SystemExit, match="different `full_flow` configuration"):
        check_cache(dataclasses.replace(per_task, train_steps=10), tmp_path / "per_task")


def test_a_methods_own_settings_may_change_until_it_has_stages(tmp_path):
    import json

    from tacvla.benchmark.cache import check_cache

    profile = PROFILES["full_flow"]
    cache = tmp_path / "full"
    check_cache(profile, cache)
    changed = {**profile.model_overrides, "diffusion_policy": ("noise.inference_steps=25",)}
    other = dataclasses.replace(profile, model_overrides=changed)
    check_cache(other, cache)  # no Diffusion Policy stage yet: the new settings are stamped
    (cache / "train" / "diffusion_policy" / "in_box").mkdir(parents=True)
    check_cache(other, cache)  # the same settings again
    with pytest.raises(SystemExit, match="holds diffusion_policy stages"):
        check_cache(profile, cache)
    (cache / "train" / "tacvla" / "in_box").mkdir(parents=True)
    rates = {**profile.learning_rates, "no_tactile": 1e-3}  # a method without stages
    check_cache(dataclasses.replace(other, learning_rates=rates), cache)
    with pytest.raises(SystemExit, match="holds tacvla stages"):
        configs = {**profile.model_configs, "tacvla": "tiny"}
        check_cache(dataclasses.replace(other, model_configs=configs), cache)
    stamp = json.loads((cache / "profile.json").read_text())
    assert stamp["methods"]["no_tactile"]["learning_rate"] == 1e-3
    assert stamp["methods"]["diffusion_policy"]["model_overrides"] == ["noise.inference_steps=25"]


def test_a_stamp_of_the_earlier_flat_layout_still_reads(tmp_path):
    import json

    from tacvla.benchmark.cache import check_cache

    profile = PROFILES["full_flow"]
    cache = tmp_path / "full"
    ignored = ("methods", "eval_workers", "fit_frames", "validation_demos", "tasks")
    flat = {k: v for k, v in dataclasses.asdict(profile).items() if k not in ignored}
    cache.mkdir()
    (cache / "profile.json").write_text(json.dumps(flat, indent=2, sort_keys=True))
    (cache / "train" / "tacvla" / "in_box").mkdir(parents=True)
    # A partial run's restamp keeps the other methods' settings.
    check_cache(dataclasses.replace(profile, methods=("dp3",)), cache)
    stamp = json.loads((cache / "profile.json").read_text())
    assert "settings" in stamp and {"dp3", "tacvla", "diffusion_policy"} <= set(stamp["methods"])
    configs = {**profile.model_configs, "tacvla": "tiny"}
    with pytest.raises(SystemExit, match="holds tacvla stages"):
        check_cache(dataclasses.replace(profile, model_configs=configs), cache)
    (cache / "profile.json").write_text(json.dumps(flat, indent=2, sort_keys=True))
    with pytest.raises(SystemExit, match="holds tacvla stages"):  # read directly, too
        check_cache(dataclasses.replace(profile, model_configs=configs), cache)


def test_summary_and_tables_from_episode_records(tmp_path):
    profile = dataclasses.replace(PROFILES["micro"], tasks=("tight_shaft", "in_box"))
    cache = tmp_path / "cache"
    for method, wins in (("tacvla", 2), ("no_tactile", 0)):
        for task, condition in profile.cells():
            for seed in range(3):
                record = EpisodeRecord(
                    method, task, condition, 1_000_000 + seed, seed < wins, 10, None, 0, 0.1
                )
                append_record(cache / "eval" / method / "episodes.jsonl", record)
    profile = dataclasses.replace(profile, methods=("tacvla", "no_tactile"))
    (cache / "train" / "tacvla").mkdir(parents=True)
    (cache / "train" / "tacvla" / "all.done").write_text("")  # finished, never clocked
    out = write_results(profile, cache, tmp_path / "results", "tacvla benchmark --x", 12.0, [])
    summary = json.loads((out / "summary.json").read_text())
    _check_summary(summary, "micro")
    by_cell = {(c["method"], c["task"], c["condition"]): c for c in summary["cells"]}
    assert by_cell[("tacvla", "in_box", "human_disturbance")]["successes"] == 2
    assert by_cell[("no_tactile", "tight_shaft", "block_camera")] == {
        "method": "no_tactile",
        "task": "tight_shaft",
        "condition": "block_camera",
        "successes": 0,
        "episodes": 3,
    }
    text = (out / "results.md").read_text()
    assert "not clocked, run before the stage ledger: train/tacvla/all)" in text
    assert summary["wall_s"] == 12.0  # no ledger: this invocation's time
    assert "| TacVLA | 2/3 67% [21, 94] | 66.7% | 2/3 67% [21, 94] |" in text
    assert "- TacVLA: 2/3 67% [21, 94]" in text  # the recovery rate under disturbance
    assert (out / "block_camera.png").is_file()


def test_the_stage_clock_returns_this_invocations_seconds_and_the_ledger_sums_them(
    tmp_path, monkeypatch
):
    from tacvla.benchmark import cache as benchmark_cache

    ticks = iter([10.0, 12.5, 20.0, 21.0])
    monkeypatch.setattr(benchmark_cache.time, "perf_counter", lambda: next(ticks))
    seconds = []
    for _ in range(2):  # a stage interrupted once and resumed
        with benchmark_cache.stage_clock(tmp_path, "train/tacvla/all") as clock:
            pass
        seconds.append(clock.seconds)
    assert seconds == [2.5, 1.0]
    ledger = json.loads((tmp_path / benchmark_cache.STAGE_SECONDS_FILE).read_text())
    assert ledger == {"train/tacvla/all": 3.5}


def test_the_report_names_every_stages_commit_and_require_clean_refuses_a_mix(
    tmp_path, monkeypatch
):
    from tacvla import provenance
    from tacvla.benchmark import cache as benchmark_cache

    monkeypatch.setattr(provenance, "git_commit", lambda: "c0ffee")
    profile = dataclasses.replace(PROFILES["micro"], methods=("tacvla",))
    cache = tmp_path / "cache"
    benchmark_cache.mark_done(cache / "data" / "tight_shaft")  # this code
    (cache / "validation").mkdir(parents=True)
    (cache / "validation" / "tight_shaft.done").write_text("2025-01-01T00:00:00\n")  # old
    monkeypatch.setattr(provenance, "git_commit", lambda: "beef-dirty")
    with benchmark_cache.stage_clock(cache, "train/tacvla/all"):
        pass
    benchmark_cache.mark_done(cache / "train" / "tacvla" / "all")
    monkeypatch.setattr(provenance, "git_commit", lambda: "c0ffee")

    commits = benchmark_cache.stage_commits(profile, cache)
    assert commits == {
        "collect/tight_shaft": "c0ffee",
        "validation/tight_shaft": "commit not recorded",  # an old marker still counts as done
        "train/tacvla/all": "beef-dirty",
    }
    out = write_results(profile, cache, tmp_path / "results", "tacvla benchmark", 1.0, [])
    text = (out / "results.md").read_text()
    assert "The stages come from 3 code version(s), this report from `c0ffee`" in text
    assert "| `beef-dirty` | train/tacvla/all |" in text
    assert json.loads((out / "summary.json").read_text())["stage_commits"] == commits
    with pytest.raises(SystemExit, match="validation/tight_shaft: commit not recorded"):
        benchmark_cache.check_clean(profile, cache)
    monkeypatch.setattr(provenance, "git_commit", lambda: "c0ffee-dirty")
    with pytest.raises(SystemExit, match="commit your changes"):
        benchmark_cache.check_clean(profile, cache)

    # one commit everywhere: said in a line, and --require-clean lets it run
    monkeypatch.setattr(provenance, "git_commit", lambda: "c0ffee")
    (cache / "validation" / "tight_shaft.done").unlink()
    (cache / "train" / "tacvla" / "all.done").unlink()
    benchmark_cache.check_clean(profile, cache)
    out = write_results(profile, cache, tmp_path / "results", "tacvla benchmark", 1.0, [])
    assert (
        "Every stage ran at commit `c0ffee`, as did this report."
        in (out / "results.md").read_text()
    )


def test_a_partial_runs_stage_time_counts_only_its_own_stages(tmp_path):
    from tacvla.benchmark.cache import STAGE_SECONDS_FILE, stage_seconds

    cache = tmp_path / "full"
    cache.mkdir()
    ledger = {
        "collect/tight_shaft": 1.0,
        "collect/in_box": 10.0,
        "validation/tight_shaft": 2.0,
        "train/tacvla/tight_shaft": 100.0,
        "train/tacvla/in_box": 1000.0,
        "train/dp3/tight_shaft": 10000.0,
        "eval/tacvla/tight_shaft": 20.0,
        "fit/tacvla/tight_shaft": 4.0,
        "fit/tacvla/in_box": 40.0,
    }
    (cache / STAGE_SECONDS_FILE).write_text(json.dumps(ledger))
    profile = dataclasses.replace(
        PROFILES["full_flow"], tasks=("tight_shaft",), methods=("tacvla",)
    )
    assert stage_seconds(profile, cache) == (127.0, [])
    both = dataclasses.replace(profile, tasks=("tight_shaft", "in_box"))
    assert stage_seconds(both, cache)[0] == 127.0 + 10.0 + 1000.0 + 40.0


def _partial_report(tmp_path, name, method, task, wins, commit, monkeypatch):
    # One partial run's report: `method` on `task`, `wins` of 3 seeds in every cell, a fit
    # and a collection stage finished at `commit`.
    from tacvla import provenance
    from tacvla.benchmark import cache as benchmark_cache

    monkeypatch.setattr(provenance, "git_commit", lambda: commit)
    profile = dataclasses.replace(PROFILES["micro"], tasks=(task,), methods=(method,))
    cache = tmp_path / name / "cache"
    for task_, condition in profile.cells():
        for seed in range(3):
            record = EpisodeRecord(
                method, task_, condition, 1_000_000 + seed, seed < wins, 10, None, 0, 0.1
            )
            append_record(cache / "eval" / method / "episodes.jsonl", record)
    fit = {"train": {"mean": 0.25}, "held_out": {"mean": 0.5}, "frames_asked": 2}
    (cache / "fit" / method).mkdir(parents=True)
    (cache / "fit" / method / f"{task}.json").write_text(json.dumps(fit))
    benchmark_cache.mark_done(cache / "data" / task)
    return write_results(profile, cache, tmp_path / name / "results", "tacvla benchmark", 1.0, [])


def test_merging_partial_reports_keeps_each_cell_fit_and_commit(tmp_path, monkeypatch):
    from tacvla import provenance

    t1 = _partial_report(tmp_path, "a", "tacvla", "tight_shaft", 2, "c1", monkeypatch)
    box = _partial_report(tmp_path, "b", "dp3", "in_box", 1, "c2", monkeypatch)
    again = _partial_report(tmp_path, "c", "tacvla", "tight_shaft", 2, "c3", monkeypatch)
    monkeypatch.setattr(provenance, "git_commit", lambda: "c4")
    profile = dataclasses.replace(
        PROFILES["micro"], tasks=("tight_shaft", "in_box"), methods=("tacvla", "dp3")
    )
    out = merge_reports(profile, [t1, box, again], tmp_path / "merged", "tacvla benchmark --m")
    summary = json.loads((out / "summary.json").read_text())
    cells = {(c["method"], c["task"], c["condition"]): c["successes"] for c in summary["cells"]}
    assert cells == {
        ("tacvla", "tight_shaft", "nominal"): 2,
        ("tacvla", "tight_shaft", "block_camera"): 2,
        ("dp3", "in_box", "nominal"): 1,
        ("dp3", "in_box", "human_disturbance"): 1,
    }
    assert sorted((f["method"], f["task"]) for f in summary["fits"]) == [
        ("dp3", "in_box"),
        ("tacvla", "tight_shaft"),
    ]
    # The same dataset collected at two commits is listed once per report.
    collected = {k: v for k, v in summary["stage_commits"].items() if k.startswith("collect")}
    assert collected == {
        f"collect/tight_shaft ({t1.as_posix()})": "c1",
        f"collect/tight_shaft ({again.as_posix()})": "c3",
        "collect/in_box": "c2",
    }
    assert [s["commit"] for s in summary["sources"]] == ["c1", "c2", "c3"]
    text = (out / "results.md").read_text()
    assert "| TacVLA | 0.25 / 0.50 | - |" in text
    assert "| 3D Diffusion Policy + tactile | - | 0.25 / 0.50 |" in text
    assert "Assembled from 3 reports of partial runs" in text
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 12

    from tacvla.benchmark import main  # the command line: the same report, under the profile

    main(["--profile", "micro", "--merge", str(t1), str(box), "--results-dir", str(tmp_path)])
    assert len(json.loads((tmp_path / "micro" / "summary.json").read_text())["sources"]) == 2

    other = _partial_report(tmp_path, "d", "tacvla", "tight_shaft", 3, "c5", monkeypatch)
    with pytest.raises(ValueError, match="different episodes of tacvla/tight_shaft/nominal"):
        merge_reports(profile, [t1, other], tmp_path / "bad", "x")
    summary_path = t1 / "summary.json"
    summary = json.loads(summary_path.read_text())
    summary_path.write_text(json.dumps({**summary, "profile": "full"}))
    with pytest.raises(ValueError, match="reports profile 'full', not 'micro'"):
        merge_reports(profile, [t1], tmp_path / "bad", "x")
    del summary["fits"]
    summary_path.write_text(json.dumps(summary))
    with pytest.raises(ValueError, match="has no `fits`"):
        merge_reports(profile, [t1], tmp_path / "bad", "x")
    with pytest.raises(ValueError, match="is not a benchmark report"):
        merge_reports(profile, [tmp_path], tmp_path / "bad", "x")


PIECES = ("tacvla.sim", "tacvla.data.collect", "tacvla.baselines", "tacvla.model.inference")


@pytest.mark.skipif(
    any(importlib.util.find_spec(p) is None for p in PIECES),
    reason="needs the simulator, data collection, baselines and the TacVLA inference policy",
)
def test_micro_profile_end_to_end_and_resumes(tmp_path):
    cache, results = tmp_path / "cache", tmp_path / "results"
    out = run_benchmark(PROFILES["micro"], cache, results, "tacvla benchmark --profile micro")
    summary = json.loads((Path(out) / "summary.json").read_text())
    _check_summary(summary, "micro")
    cells = {(c["method"], c["task"], c["condition"]) for c in summary["cells"]}
    assert cells == {(m, "tight_shaft", c) for m in METHODS for c in ("nominal", "block_camera")}
    assert all(c["episodes"] == 1 for c in summary["cells"])
    text = (Path(out) / "results.md").read_text()
    assert "## Open-loop fit: training / held-out demonstrations" in text
    for method in METHODS:
        fit = json.loads((cache / "micro" / "fit" / method / "tight_shaft.json").read_text())
        for split in ("train", "held_out"):
            assert fit[split]["frames"] == PROFILES["micro"].fit_frames
            assert len(fit[split]["relative_mse"]) == 7  # the simulator's action dims
        assert fit["held_out"]["datasets"] == [str(cache / "micro" / "validation" / "tight_shaft")]
        snapshot = cache / "micro" / "train" / method / "all" / "policy_step000002"
        assert (snapshot / "method.json").is_file()  # the profile's export_every
    from tacvla.data.collect import SEED_COLUMN
    from tacvla.data.lerobot_v3 import LeRobotV3Dataset
    from tacvla.data.seeds import VALIDATION_SEED_START

    held_out = LeRobotV3Dataset(cache / "micro" / "validation" / "tight_shaft")
    assert held_out.num_episodes == PROFILES["micro"].validation_demos
    assert all(e[SEED_COLUMN] >= VALIDATION_SEED_START for e in held_out.episodes)
    episodes = (Path(out) / "episodes.jsonl").read_text().splitlines()
    assert len(episodes) == sum(c["episodes"] for c in summary["cells"])
    ledger = json.loads((cache / "micro" / "stage_seconds.json").read_text())
    assert {k.split("/")[0] for k in ledger} == {"collect", "validation", "train", "eval", "fit"}
    assert set(summary["stage_commits"]) == set(ledger)  # every stage names its commit
    assert set(summary["stage_commits"].values()) == {summary["commit"]}
    assert "not clocked" not in text
    costs = json.loads((cache / "costs.json").read_text())  # what the next plan estimates from
    for method in METHODS:
        assert costs[f"fit_frame/{method}"] > 0 and costs[f"train_setup/{method}"] >= 0

    # A rerun finds every stage done and only rewrites the report: no stage clocks more time,
    # and the summary still reports the first run's stage time.
    again = run_benchmark(PROFILES["micro"], cache, results, "tacvla benchmark --profile micro")
    rerun = json.loads((Path(again) / "summary.json").read_text())
    assert rerun["cells"] == summary["cells"]
    assert json.loads((cache / "micro" / "stage_seconds.json").read_text()) == ledger
    assert rerun["wall_s"] >= sum(ledger.values()) - 0.1


@pytest.mark.slow
@pytest.mark.skipif(
    any(importlib.util.find_spec(p) is None for p in PIECES), reason="needs every piece"
)
def test_micro_profile_per_task_protocol_in_a_worker_pool(tmp_path):
    import torch

    from tacvla.evaluate.open_loop import method_open_loop_fit
    from tacvla.methods import load_exported

    profile = dataclasses.replace(
        PROFILES["micro"],
        tasks=("tight_shaft", "in_box"),
        protocol="per_task",
        methods=("tacvla", "diffusion_policy"),
        eval_workers=2,  # one pool collects, evaluates and fits for the whole run
    )
    out = run_benchmark(profile, tmp_path / "cache", tmp_path / "results", "per-task test")
    summary = json.loads((Path(out) / "summary.json").read_text())
    assert {(c["method"], c["task"]) for c in summary["cells"]} == {
        (m, t) for m in profile.methods for t in profile.tasks
    }
    cache = tmp_path / "cache" / "micro"
    ledger = json.loads((cache / "stage_seconds.json").read_text())
    assert set(ledger) == set(summary["stage_commits"])
    assert {k for k in ledger if k.startswith(("collect", "validation", "fit"))} == {
        f"{stage}/{task}" for stage in ("collect", "validation") for task in profile.tasks
    } | {f"fit/{m}/{t}" for m in profile.methods for t in profile.tasks}
    for method in profile.methods:  # one model per task
        for task in profile.tasks:
            policy = cache / "train" / method / task / "policy"
            assert policy.is_dir()
            # A worker's fit is the one this process computes: sampling depends on no
            # process's state (TacVLA's noise included).
            fit = json.loads((cache / "fit" / method / f"{task}.json").read_text())
            torch.manual_seed(12345)  # whatever this process drew before
            here = method_open_loop_fit(
                *load_exported(policy), cache / "data" / task, frames=profile.fit_frames
            )
            assert fit["train"]["relative_mse"] == list(here.relative_mse)


def _add_keys(path: str, prefix: str, count: int) -> None:
    from tacvla.benchmark.cache import update_json

    for i in range(count):
        update_json(Path(path), lambda data, key=f"{prefix}{i}": data.update({key: 0}))


def test_two_processes_updating_one_ledger_lose_nothing(tmp_path):
    # Two benchmark runs over disjoint methods share a cache: their ledger updates
    # (read, change, write) must not overwrite each other's.
    import multiprocessing

    ledger = tmp_path / "stage_seconds.json"
    context = multiprocessing.get_context("fork")
    workers = [
        context.Process(target=_add_keys, args=(str(ledger), prefix, 150)) for prefix in "ab"
    ]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join(60)
    assert [w.exitcode for w in workers] == [0, 0]
    assert len(json.loads(ledger.read_text())) == 300


def test_full_dart_perturbs_only_the_training_demonstrations(tmp_path, monkeypatch):
    import tacvla.data.collect as collect_module
    from tacvla.benchmark.stages import _collect

    recorded = []

    def fake_collect(config):
        recorded.append((config.out.parent.name, config.seed_start, config.perturb_std))
        return collect_module.CollectReport(0, 0, 0, 0.0, config.seed_start)

    monkeypatch.setattr(collect_module, "collect", fake_collect)
    for name, std in (("full_flow", 0.0), ("full_dart", 0.02)):
        cache = tmp_path / name
        _collect(PROFILES[name], cache, "tight_shaft", tmp_path)
        _collect(PROFILES[name], cache, "tight_shaft", tmp_path, validation=True)
        assert recorded[-2:] == [("data", 0, std), ("validation", 500_000, 0.0)]
    assert "DART" in PROFILES["full_dart"].protocol_text()
    assert "DART" not in PROFILES["full_flow"].protocol_text()


def test_a_lossless_profile_records_every_demonstration_losslessly(tmp_path, monkeypatch):
    import tacvla.data.collect as collect_module
    from tacvla.benchmark.stages import _collect

    recorded = []

    def fake_collect(config):
        recorded.append((config.out.parent.name, config.lossless_video))
        return collect_module.CollectReport(0, 0, 0, 0.0, config.seed_start)

    monkeypatch.setattr(collect_module, "collect", fake_collect)
    lossless = dataclasses.replace(PROFILES["full_flow"], lossless_video=True)
    for profile, expected in ((PROFILES["full_flow"], False), (lossless, True)):
        cache = tmp_path / str(expected)
        _collect(profile, cache, "tight_shaft", tmp_path)
        _collect(profile, cache, "tight_shaft", tmp_path, validation=True)
        assert recorded[-2:] == [("data", expected), ("validation", expected)]
    assert "losslessly" in lossless.protocol_text()
    assert "losslessly" not in PROFILES["full_flow"].protocol_text()
    named = PROFILES["full_lossless"]  # `full` but for the recording
    assert dataclasses.replace(
        named, name="full_flow", note=PROFILES["full_flow"].note
    ) == dataclasses.replace(PROFILES["full_flow"], lossless_video=True)


def test_full_dart_lossless_is_full_on_both_recordings_with_pad_shifts_for_tacvla_only():
    both = PROFILES["full_dart_lossless"]
    full = PROFILES["full_flow"]
    assert (both.demo_perturb_std, both.lossless_video) == (0.02, True)
    for method, overrides in full.model_overrides.items():
        extra = ("tactile_shift_rows=3",) if method in TACVLA_FAMILY else ()
        assert both.model_overrides[method] == (*overrides, *extra)
    assert "DART" in both.protocol_text() and "losslessly" in both.protocol_text()
    rest = dict(name="full_flow", note=full.note, model_overrides=full.model_overrides)
    assert dataclasses.replace(both, **rest) == dataclasses.replace(
        full, demo_perturb_std=0.02, lossless_video=True
    )


def test_full_lossless_camera_blank_adds_camera_dropout_for_the_tacvla_family_only():
    dropout = PROFILES["full_lossless_camera_blank"]
    lossless = PROFILES["full_lossless"]
    for method, overrides in lossless.model_overrides.items():
        extra = ("camera_blank_prob=0.25",) if method in TACVLA_FAMILY else ()
        assert dropout.model_overrides[method] == (*overrides, *extra)
    rest = dict(name=lossless.name, note=lossless.note, model_overrides=lossless.model_overrides)
    assert dataclasses.replace(dropout, **rest) == lossless


def test_full_lossless_regression_changes_the_tacvla_familys_objective_ema_and_the_budget():
    regression = PROFILES["full_lossless_regression"]
    lossless = PROFILES["full_lossless"]
    for method, overrides in lossless.model_overrides.items():
        extra = ("tactile_shift_rows=3", "objective=regression") if method in TACVLA_FAMILY else ()
        assert regression.model_overrides[method] == (*overrides, *extra)
        expected = 0.99 if method in TACVLA_FAMILY else None  # None: the baselines' own EMA
        assert regression.ema_decay_of(method) == expected
    assert "3000 steps" in regression.protocol_text()
    rest = dict(name=lossless.name, note=lossless.note, model_overrides=lossless.model_overrides)
    assert dataclasses.replace(regression, ema_decays={}, train_steps=6000, **rest) == lossless


def test_the_train_stage_gives_each_method_its_own_ema_decay(tmp_path, monkeypatch):
    import tacvla.train as train_module
    from tacvla.benchmark.stages import _train

    configs = []
    monkeypatch.setattr(train_module, "train_on_datasets", configs.append)
    monkeypatch.setattr("tacvla.benchmark.stages.mark_done", lambda path: None)
    profile = dataclasses.replace(PROFILES["micro"], ema_decays={"tacvla": 0.99})
    for method in ("tacvla", "no_tactile"):
        _train(profile, tmp_path / "cache", method, "all", [], tmp_path)
    assert [c.ema_decay for c in configs] == [0.99, 0.0]  # micro's own 0.0 for the rest


def test_a_stamp_from_before_per_method_ema_still_reads(tmp_path):
    from tacvla.benchmark.cache import PROFILE_STAMP, check_cache

    cache = tmp_path / "full"
    check_cache(PROFILES["full_flow"], cache)
    stamp = json.loads((cache / PROFILE_STAMP).read_text())
    for entry in stamp["methods"].values():
        del entry["ema_decay"]  # what stamps before it held
    (cache / PROFILE_STAMP).write_text(json.dumps(stamp))
    (cache / "train" / "tacvla" / "in_box").mkdir(parents=True)
    check_cache(PROFILES["full_flow"], cache)
    with pytest.raises(SystemExit, match="holds tacvla stages"):
        check_cache(dataclasses.replace(PROFILES["full_flow"], ema_decays={"tacvla": 0.99}), cache)


def test_a_full_cache_stamped_before_dart_existed_still_reads(tmp_path):
    from tacvla.benchmark.cache import PROFILE_STAMP, check_cache

    cache = tmp_path / "full"
    check_cache(PROFILES["full_flow"], cache)
    stamp = json.loads((cache / PROFILE_STAMP).read_text())
    assert "demo_perturb_std" not in stamp["settings"]  # what stamps before it held
    check_cache(PROFILES["full_flow"], cache)
    with pytest.raises(SystemExit, match="different `full_dart` configuration"):
        check_cache(PROFILES["full_dart"], cache)
    check_cache(PROFILES["full_dart"], tmp_path / "full_dart")
    dart = json.loads((tmp_path / "full_dart" / PROFILE_STAMP).read_text())
    assert dart["settings"]["demo_perturb_std"] == 0.02
    assert "lossless_video" not in stamp["settings"]  # nor did they hold this one
    with pytest.raises(SystemExit, match="different `full_flow` configuration"):
        check_cache(dataclasses.replace(PROFILES["full_flow"], lossless_video=True), cache)


def test_stages_in_the_pool_return_in_order_and_raise_here():
    import operator

    from tacvla.benchmark.stages import _in_pool
    from tacvla.evaluate.runner import worker_pool

    calls = [(base, 2) for base in range(6)]
    assert _in_pool(None, pow, calls, "serial") == [0, 1, 4, 9, 16, 25]
    with worker_pool(2) as pool:
        assert _in_pool(pool, pow, calls, "pooled") == [0, 1, 4, 9, 16, 25]
        with pytest.raises(ZeroDivisionError):
            _in_pool(pool, operator.truediv, [(1, 1), (1, 0)], "failing")


def test_full_contact_aware_evaluates_full_lossless_regressions_models_in_their_cache():
    from tacvla.benchmark.profiles import PAPER_EXECUTION

    source, derived = PROFILES["full_lossless_regression"], PROFILES["full_contact_aware"]
    assert (derived.execution.free_steps, derived.execution.ensemble) == (1, 0.01)
    back = dict(name=source.name, note=source.note, execution=PAPER_EXECUTION, models_from=None)
    assert dataclasses.replace(derived, **back) == source  # nothing else differs
    assert (derived.cache_name, source.cache_name) == (source.name, source.name)
    assert (derived.eval_stage, source.eval_stage) == ("eval_contact_aware", "eval")
    assert "execution `contact_aware`: a re-plan after 1" in derived.protocol_text()
    assert "execution" not in source.protocol_text()
    assert "weighted mean, decay 0.01" in derived.protocol_text()
    median = PROFILES["full"]
    assert dataclasses.replace(median, **back) == source
    assert (median.cache_name, median.eval_stage) == (source.name, "eval_median_ensemble")
    assert "each chunk runs 1 action(s)" in median.protocol_text()
    assert "weighted median" in median.protocol_text()


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_the_training_seed_profiles_are_full_but_for_the_seed(seed):
    full, again = PROFILES["full"], PROFILES[f"full_seed{seed}"]
    assert again.train_seed == seed and full.train_seed == 0
    assert dataclasses.replace(again, name="full", note=full.note, train_seed=0) == full
    assert again.cache_name == full.cache_name  # the same demonstrations, beside seed 0


def test_profiles_sharing_a_cache_keep_their_executions_apart(tmp_path):
    from tacvla.benchmark.cache import PROFILE_STAMP, check_cache
    from tacvla.benchmark.profiles import CONTACT_AWARE

    source, derived = PROFILES["full_lossless_regression"], PROFILES["full_contact_aware"]
    cache = tmp_path / source.cache_name
    check_cache(source, cache)
    stamp = json.loads((cache / PROFILE_STAMP).read_text())
    stamp["settings"] |= {"name": source.name, "note": source.note}  # as stamps before held
    (cache / PROFILE_STAMP).write_text(json.dumps(stamp))
    check_cache(derived, cache)  # the same training and cells, another execution
    check_cache(source, cache)
    executions = json.loads((cache / PROFILE_STAMP).read_text())["executions"]
    assert executions["contact_aware"] == CONTACT_AWARE.settings()
    assert set(executions) == {"chunked", "contact_aware"}
    with pytest.raises(SystemExit, match="different `full_contact_aware` configuration"):
        check_cache(dataclasses.replace(derived, episodes=100), cache)
    # the execution's name now meaning other settings: refused once it has episodes
    retuned = dataclasses.replace(
        derived, execution=dataclasses.replace(CONTACT_AWARE, ensemble=0.1)
    )
    check_cache(retuned, cache)
    check_cache(derived, cache)
    (cache / "eval_contact_aware" / "tacvla").mkdir(parents=True)
    with pytest.raises(SystemExit, match="episodes of execution 'contact_aware'"):
        check_cache(retuned, cache)
    stamp = json.loads((cache / PROFILE_STAMP).read_text())  # as stamps before the statistic
    stamp["executions"]["contact_aware"] = {
        "name": "contact_aware",
        "free_steps": 1,
        "ensemble": 0.01,
    }
    (cache / PROFILE_STAMP).write_text(json.dumps(stamp))
    check_cache(derived, cache)
    median = dataclasses.replace(CONTACT_AWARE, statistic="median")
    with pytest.raises(SystemExit, match="episodes of execution 'contact_aware'"):
        check_cache(dataclasses.replace(derived, execution=median), cache)
    (cache / "train" / "tacvla").mkdir(parents=True)  # a method's settings, as before
    other = dataclasses.replace(derived, learning_rates={"tacvla": 1.0})
    with pytest.raises(SystemExit, match="eval_contact_aware/tacvla"):
        check_cache(other, cache)


def test_the_eval_stage_runs_the_profiles_execution_into_its_own_folder(tmp_path, monkeypatch):
    from tacvla.benchmark import stages
    from tacvla.benchmark.cache import stage_seconds
    from tacvla.benchmark.costs import read_costs

    plans = []

    def fake_evaluate(source, plan, output, pool):
        plans.append(plan)
        for (task, condition), seed in zip(plan.cell_list(), plan.seeds, strict=False):
            record = EpisodeRecord(
                plan.method_label,
                task,
                condition,
                seed,
                plan.execution.free_steps == 1,
                10,
                None,
                0,
                0.1,
            )
            append_record(output / "episodes.jsonl", record)

    monkeypatch.setattr(stages, "evaluate", fake_evaluate)
    source = dataclasses.replace(PROFILES["micro"], methods=("tacvla",))
    derived = dataclasses.replace(
        source,
        name="micro_ca",
        execution=PROFILES["full_contact_aware"].execution,
        models_from="micro",
    )
    cache = tmp_path / "cache" / "micro"
    for profile in (source, derived):
        stages._evaluate(profile, cache, "tacvla", "all", tmp_path / "p", tmp_path / "cache", None)
    assert [(p.execution.free_steps, p.execution.ensemble) for p in plans] == [
        (None, None),
        (1, 0.01),
    ]
    assert (cache / "eval" / "tacvla" / "all.done").is_file()
    assert (cache / "eval_contact_aware" / "tacvla" / "all.done").is_file()
    costs = read_costs(tmp_path / "cache")
    assert {"eval_step/tacvla", "eval_step/tacvla@contact_aware"} <= set(costs)
    for profile, won in ((source, 0), (derived, 1)):
        out = write_results(profile, cache, tmp_path / profile.name, "tacvla benchmark", 1.0, [])
        cells = json.loads((out / "summary.json").read_text())["cells"]
        assert [c["successes"] for c in cells] == [won]  # each reads its own episodes
        ledger_s, _ = stage_seconds(profile, cache)
        assert ledger_s == pytest.approx(
            json.loads((cache / "stage_seconds.json").read_text())[
                f"{profile.eval_stage}/tacvla/all"
            ]
        )


def test_a_training_seed_trains_and_evaluates_beside_seed_0_in_the_same_cache(
    tmp_path, monkeypatch
):
    import tacvla.train
    from tacvla.benchmark import stages
    from tacvla.benchmark.cache import check_cache, stage_commits

    trained = []

    def fake_train(config):
        trained.append((config.seed, Path(config.output_dir).relative_to(cache).parts[0]))

    def fake_evaluate(source, plan, output, pool):
        record = EpisodeRecord(
            "tacvla",
            "tight_shaft",
            "nominal",
            plan.seeds[0],
            "seed1" in str(output),
            9,
            None,
            0,
            0.1,
        )
        append_record(output / "episodes.jsonl", record)

    monkeypatch.setattr(tacvla.train, "train_on_datasets", fake_train)
    monkeypatch.setattr(stages, "evaluate", fake_evaluate)
    seed0 = dataclasses.replace(PROFILES["micro"], methods=("tacvla",))
    seed1 = dataclasses.replace(seed0, name="micro_seed1", models_from="micro", train_seed=1)
    cache = tmp_path / "cache" / "micro"
    for profile in (seed0, seed1):
        check_cache(profile, cache)  # one cache: the seed is not a setting of it
        policy = stages._train(profile, cache, "tacvla", "all", [], tmp_path / "cache")
        stages._evaluate(profile, cache, "tacvla", "all", policy, tmp_path / "cache", None)
    assert trained == [(0, "train"), (1, "train_seed1")]
    assert (cache / "eval_seed1" / "tacvla" / "all.done").is_file()
    assert "from training seed 1" in seed1.protocol_text()
    assert "training seed" not in seed0.protocol_text()
    for profile, won in ((seed0, 0), (seed1, 1)):
        out = write_results(profile, cache, tmp_path / profile.name, "tacvla benchmark", 1.0, [])
        cells = json.loads((out / "summary.json").read_text())["cells"]
        assert [c["successes"] for c in cells] == [won]  # each reads its own models' episodes
        own = {s.split("/")[0] for s in stage_commits(profile, cache)}
        assert own == {profile.train_stage, profile.eval_stage}
    # a method's settings changed while only the seed-1 folders hold its stages: refused
    for seed_0_stage in ("train", "eval"):
        shutil.rmtree(cache / seed_0_stage / "tacvla")
    other = dataclasses.replace(seed0, learning_rates={"tacvla": 1.0})
    with pytest.raises(SystemExit, match="train_seed1/tacvla"):
        check_cache(other, cache)


def test_the_hand_steps_profiles_step_from_the_hand_in_collection_and_evaluation(
    tmp_path, monkeypatch
):
    import tacvla.benchmark.stages as stages
    import tacvla.data.collect as collect_module

    hand, full = PROFILES["full_hand_steps"], PROFILES["full"]
    rest = dict(name="full", note=full.note, models_from=full.models_from)
    assert dataclasses.replace(hand, **rest) == dataclasses.replace(full, position_steps="hand")
    assert hand.cache_name == "full_hand_steps" != full.cache_name  # new demonstrations
    again = PROFILES["full_hand_steps_seed3"]
    assert (again.cache_name, again.train_seed, again.position_steps) == (hand.name, 3, "hand")
    assert "stepping from the hand" in hand.protocol_text()
    assert "stepping" not in full.protocol_text()

    collected, plans = [], []

    def fake_collect(config):
        collected.append(config.position_steps)
        return collect_module.CollectReport(0, 0, 0, 0.0, config.seed_start)

    monkeypatch.setattr(collect_module, "collect", fake_collect)
    monkeypatch.setattr(stages, "evaluate", lambda source, plan, *a: plans.append(plan))
    monkeypatch.setattr(stages, "read_records", lambda path: [])
    for profile in (full, hand):
        cache = tmp_path / profile.name
        stages._collect(profile, cache, "tight_shaft", tmp_path)
        stages._evaluate(profile, cache, "tacvla", "tight_shaft", tmp_path, tmp_path, None)
    assert collected == ["target", "hand"]
    assert [p.position_steps for p in plans] == ["target", "hand"]
