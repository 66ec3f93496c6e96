import json
import logging
import os
import subprocess
import sys
from dataclasses import replace

import pytest
from eval_fakes import (
    CENSUS_DIR_VARIABLE,
    ENV_LOG,
    SCRIPTED,
    HistoryPolicy,
    ReachEnv,
    ScriptedPolicy,
    logged_reach_env,
    reach_env,
)

from tacvla.contact_rule import VITAC_PAD
from tacvla.evaluate import EvalPlan, PolicySource, evaluate, run_episode, write_report
from tacvla.evaluate.report import cells_from_records, read_records
from tacvla.evaluate.runner import worker_pool
from tacvla.serve.broker import PAPER_EXECUTION as PAPER
from tacvla.serve.broker import ChunkExecution
from tacvla.task_facts import TASK_IDS


def test_episode_counts_steps_contact_and_replans():
    ScriptedPolicy.infer_calls = 0
    fields = run_episode(ScriptedPolicy(), ReachEnv(), seed=0, execute_steps=3, prompt="reach")
    assert fields["success"] and fields["steps"] == 10
    assert fields["first_contact_step"] == 6  # x = 0.6 is observed before the 7th action
    assert fields["gate_open_steps"] == 4  # chunks inferred at x = 0.6 and 0.9 (3 + 1 steps)
    assert ScriptedPolicy.infer_calls == 4  # ceil(10 / 3) chunks


def test_free_steps_replan_every_step_until_the_pad_touches():
    ScriptedPolicy.infer_calls = 0
    free = ChunkExecution(free_steps=1)
    fields = run_episode(ScriptedPolicy(), ReachEnv(), 0, 3, "reach", execution=free)
    assert fields["success"] and fields["steps"] == 10
    # one chunk per step at x = 0 ... 0.5, then in contact 3 actions (x = 0.6) and 1 (x = 0.9)
    assert ScriptedPolicy.infer_calls == 6 + 2


def test_an_evaluation_plan_hands_its_free_steps_to_every_episode(tmp_path, exported):
    free = ChunkExecution(free_steps=1)
    plan = _plan(tasks=("tight_shaft",), conditions=("nominal",), seeds=(100,), execution=free)
    ScriptedPolicy.infer_calls = 0
    evaluate(PolicySource(checkpoint=exported), replace(plan, execution=PAPER), tmp_path / "a")
    assert ScriptedPolicy.infer_calls == 4  # ceil(10 / 3), as without free_steps
    ScriptedPolicy.infer_calls = 0
    evaluate(PolicySource(checkpoint=exported), plan, tmp_path / "b")
    assert ScriptedPolicy.infer_calls == 8
    ScriptedPolicy.infer_calls = 0
    records = evaluate(
        PolicySource(checkpoint=exported), _with(plan, ensemble=0.01), tmp_path / "c"
    )
    assert ScriptedPolicy.infer_calls == 8 and records[0].success  # equal chunks: the same moves
    # equal chunks move alike ensembled or not: the broker's refusals show the options arrive
    source = PolicySource(checkpoint=exported)
    with pytest.raises(ValueError, match="ensemble needs free_steps=1"):
        evaluate(source, _with(plan, free_steps=2, ensemble=0.01), tmp_path / "d")
    with pytest.raises(ValueError, match="set ensemble"):
        evaluate(source, _with(plan, fresh_dims=(0,)), tmp_path / "e")


def test_a_history_policy_sees_every_frame_in_order():
    policy = HistoryPolicy()
    fields = run_episode(policy, ReachEnv(), seed=0, execute_steps=3, prompt="reach")
    assert len(policy.seen) == fields["steps"]
    assert policy.seen == sorted(policy.seen) and len(set(policy.seen)) == len(policy.seen)


def test_failed_episode_stops_at_the_time_limit_or_max_steps():
    fields = run_episode(ScriptedPolicy(), ReachEnv(), seed=1, execute_steps=4, prompt="reach")
    assert not fields["success"] and fields["steps"] == 30
    fields = run_episode(ScriptedPolicy(), ReachEnv(), 1, 4, "reach", max_steps=7)
    assert fields["steps"] == 7


@pytest.fixture
def exported(tmp_path):
    return str(SCRIPTED.export(None, tmp_path / "policy"))


def _with(plan, **options):
    # `plan` with its execution's options replaced
    return replace(plan, execution=replace(plan.execution, **options))


def _plan(**kw):
    base = dict(
        tasks=("tight_shaft", "in_box"),
        conditions=("nominal", "block_camera"),
        seeds=(100, 101, 102),
        env_factory=reach_env,
    )
    return EvalPlan(**{**base, **kw})


def test_evaluation_resumes_per_episode(tmp_path, exported):
    records = evaluate(PolicySource(checkpoint=exported), _plan(), tmp_path / "eval")
    assert len(records) == 12
    cells = cells_from_records(records)
    assert {(c.successes, c.episodes) for c in cells} == {(2, 3)}  # seeds 100 and 102 succeed

    path = tmp_path / "eval" / "episodes.jsonl"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:-2]) + "\n" + lines[-2][:10])  # killed mid-write
    ScriptedPolicy.infer_calls = 0
    again = evaluate(PolicySource(checkpoint=exported), _plan(), tmp_path / "eval")
    assert [(r.task, r.condition, r.seed) for r in again] == [
        (r.task, r.condition, r.seed) for r in records
    ]
    assert 0 < ScriptedPolicy.infer_calls <= 2 * 10  # only the two lost episodes reran
    assert len(read_records(path)) == 12


def test_the_plans_position_steps_reach_the_env_and_the_records_settings(tmp_path, exported):
    built = []

    def factory(task, condition, image_size, needs):
        built.append(needs.position_steps)
        return reach_env(task, condition, image_size, needs)

    plan = _plan(tasks=("tight_shaft",), conditions=("nominal",), seeds=(100,))
    evaluate(PolicySource(checkpoint=exported), replace(plan, env_factory=factory), tmp_path / "t")
    hand = replace(plan, env_factory=factory, position_steps="hand")
    evaluate(PolicySource(checkpoint=exported), hand, tmp_path / "h")
    assert built == ["target", "hand"]
    # the two never share a folder: its runs.json says how its episodes stepped
    with pytest.raises(ValueError, match="position_steps target there, hand now"):
        evaluate(PolicySource(checkpoint=exported), replace(hand, seeds=(101,)), tmp_path / "t")


def test_an_evaluation_steps_as_the_policys_demonstrations_did_unless_told(tmp_path, caplog):
    built = []

    def factory(task, condition, image_size, needs):
        built.append(needs.position_steps)
        return reach_env(task, condition, image_size, needs)

    hand = str(SCRIPTED.export(None, tmp_path / "hand", position_steps="hand"))
    plan = _plan(tasks=("tight_shaft",), conditions=("nominal",), seeds=(100,), env_factory=factory)
    with caplog.at_level(logging.WARNING, logger="tacvla.evaluate.runner"):
        evaluate(PolicySource(checkpoint=hand), plan, tmp_path / "own")
        assert not caplog.records
        evaluate(
            PolicySource(checkpoint=hand), replace(plan, position_steps="target"), tmp_path / "t"
        )
    assert built == ["hand", "target"]
    assert json.loads((tmp_path / "own" / "runs.json").read_text())["settings"][
        "position_steps"
    ] == ("hand")
    assert "stepping from the hand, and is evaluated stepping from the target" in caplog.text
    # exported before method.json recorded it: the target, the only origin there was
    old = tmp_path / "old"
    SCRIPTED.export(None, old, position_steps="hand")
    (old / "method.json").write_text(json.dumps({"method": SCRIPTED.name}))
    evaluate(PolicySource(checkpoint=str(old)), plan, tmp_path / "o")
    assert built[-1] == "target"


class RobotPadReachEnv(ReachEnv):
    contact_rule = VITAC_PAD


def test_a_policy_trained_on_another_pads_rule_is_reported(tmp_path, exported, caplog):
    plan = _plan(tasks=("tight_shaft",), seeds=(100,))
    with caplog.at_level(logging.WARNING, logger="tacvla.contact_rule"):
        evaluate(PolicySource(checkpoint=exported), plan, tmp_path / "same")
        assert not caplog.records  # the scripted policy gates as the reach env's pad
        robot_pad = replace(plan, env_factory=lambda *args: (RobotPadReachEnv(), "reach"))
        evaluate(PolicySource(checkpoint=exported), robot_pad, tmp_path / "other")
    assert [r.getMessage().split(":")[0] for r in caplog.records] == ["eval tight_shaft"] * 2
    assert "above 5" in caplog.text and "above 20" in caplog.text


def test_parallel_workers_give_the_same_records(tmp_path, exported):
    plan = _plan(conditions=("nominal",))
    serial = evaluate(PolicySource(checkpoint=exported), plan, tmp_path / "serial")
    parallel = evaluate(
        PolicySource(checkpoint=exported), replace(plan, workers=2), tmp_path / "parallel"
    )

    def key(r):
        return (r.task, r.seed, r.success, r.steps, r.first_contact_step)

    assert sorted(map(key, serial)) == sorted(map(key, parallel))
    assert {r.method for r in parallel} == {"scripted"}


def test_report_writes_tables_with_intervals_and_the_figure(tmp_path, exported):
    records = evaluate(PolicySource(checkpoint=exported), _plan(videos=3), tmp_path)
    videos = sorted(p.name for p in (tmp_path / "videos").iterdir())
    assert videos == [  # the first seed of the first three cells
        "in_box_nominal_seed100.mp4",
        "tight_shaft_block_camera_seed100.mp4",
        "tight_shaft_nominal_seed100.mp4",
    ]
    report = write_report(cells_from_records(records), tmp_path, ["scripted"])
    text = report.read_text()
    assert "| Scripted | 2/3 67% [21, 94] | 66.7% | 2/3 67% [21, 94] |" in text
    assert "## block_camera" in text
    assert (tmp_path / "conditions.png").stat().st_size > 1000
    cells = json.loads((tmp_path / "cells.json").read_text())
    assert {c["condition"] for c in cells} == {"nominal", "block_camera"}


def test_policy_source_needs_exactly_one_origin():
    with pytest.raises(ValueError, match="exactly one"):
        PolicySource().open()


def test_a_remote_policy_is_evaluated_through_the_server(tmp_path):
    pytest.importorskip("websockets")
    from tacvla.serve.server import serve_in_background

    plan = _plan(
        tasks=("tight_shaft",), conditions=("nominal",), execution=ChunkExecution(execute_steps=3)
    )
    with serve_in_background(ScriptedPolicy()) as server:
        remote = evaluate(PolicySource(remote=server.url), plan, tmp_path / "remote")
    local = evaluate(
        PolicySource(checkpoint=str(SCRIPTED.export(None, tmp_path / "p"))),
        plan,
        tmp_path / "local",
    )
    assert [(r.seed, r.success, r.steps) for r in remote] == [
        (r.seed, r.success, r.steps) for r in local
    ]
    assert {r.method for r in remote} == {"remote"}


def test_evaluation_seeds_start_at_one_million(monkeypatch, exported):
    # README: demonstrations use seeds from 0, evaluation seeds from 1,000,000.
    import tacvla.evaluate

    plans = []

    def capture(source, plan, output):
        plans.append(plan)
        raise SystemExit(0)

    monkeypatch.setattr(tacvla.evaluate, "evaluate", capture)
    with pytest.raises(SystemExit):
        tacvla.evaluate.main([exported, "--episodes", "3"])
    assert plans[0].seeds == (1_000_000, 1_000_001, 1_000_002)
    # One worker per core by default, never more than there are episodes.
    assert plans[0].workers == min(len(os.sched_getaffinity(0)), 3 * len(TASK_IDS))
    assert plans[0].execution == PAPER
    flags = ["--free-steps", "1", "--ensemble", "0.01", "--ensemble-statistic", "median"]
    with pytest.raises(SystemExit):
        tacvla.evaluate.main([exported, *flags])
    assert plans[1].execution == ChunkExecution(free_steps=1, ensemble=0.01, statistic="median")


def test_reports_and_the_benchmark_label_tasks_without_importing_mujoco():
    code = (
        "import sys, tacvla.benchmark, tacvla.evaluate.report; "
        "assert 'mujoco' not in sys.modules, 'the task table pulled in the simulator'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_sampling_noise_scale_can_be_chosen_at_evaluation(tmp_path, exported):
    import torch

    from tacvla.methods import get_method
    from tacvla.model import build_policy_model, get_config
    from tacvla.model.fakes import fake_batch, fake_stats

    config = get_config("tiny").reduced()
    folder = get_method("tacvla").export(build_policy_model(config, fake_stats()), tmp_path / "p")
    batch = fake_batch(config, 1, 8, 7)

    def two_draws(scale):
        policy = PolicySource(checkpoint=str(folder), sampling_noise_scale=scale).open()[0]
        model = policy.model
        return [model.sample_actions(batch) for _ in range(2)], model.config

    (first, second), chosen = two_draws(0.0)
    assert chosen.sampling_noise_scale == 0.0
    torch.testing.assert_close(first, second)  # zero noise: deterministic
    (first, second), kept = two_draws(None)
    assert kept.sampling_noise_scale == 1.0 and not torch.allclose(first, second)
    with pytest.raises(ValueError, match="does not sample from flow noise"):
        PolicySource(checkpoint=exported, sampling_noise_scale=0.0).open()
    with pytest.raises(ValueError, match="must be >= 0"):
        PolicySource(checkpoint=str(folder), sampling_noise_scale=-1.0).open()
    # An expert trained by regression samples one step from zero noise: a scale is refused.
    regression = replace(config, objective="regression")
    folder = get_method("tacvla").export(
        build_policy_model(regression, fake_stats()), tmp_path / "regression"
    )
    with pytest.raises(ValueError, match="'regression' does not sample from flow noise"):
        PolicySource(checkpoint=str(folder), sampling_noise_scale=0.0).open()


def test_a_pool_worker_that_cannot_open_the_policy_fails_its_jobs(tmp_path):
    # A worker opens the policy with its first job of an evaluation, so the error reaches
    # the parent through that job (a pool re-spawns a worker whose initializer raises,
    # forever: a damaged policy once hung `tacvla eval --workers 2`).
    from tacvla.evaluate import runner

    missing = PolicySource(checkpoint=str(tmp_path / "nowhere"))
    untouched = runner.ThreadLimits(torch=None, blas=None, render=None)
    run = runner._Run(missing, _plan(worker_threads=untouched), tmp_path)
    with pytest.raises(FileNotFoundError):
        runner._run_job((run, ("tight_shaft", "nominal", 100)))


def test_one_pool_serves_several_evaluations_and_keeps_its_envs(tmp_path, exported, monkeypatch):
    monkeypatch.setenv(CENSUS_DIR_VARIABLE, str(tmp_path))
    plan = _plan(conditions=("nominal",), env_factory=logged_reach_env)
    source = PolicySource(checkpoint=exported)
    serial = evaluate(source, plan, tmp_path / "serial")
    (tmp_path / ENV_LOG).unlink()
    with worker_pool(2) as pool:
        first = evaluate(source, replace(plan, method_label="first"), tmp_path / "a", pool=pool)
        second = evaluate(source, replace(plan, method_label="second"), tmp_path / "b", pool=pool)

    def key(r):
        return (r.task, r.seed, r.success, r.steps, r.first_contact_step)

    assert sorted(map(key, first)) == sorted(map(key, second)) == sorted(map(key, serial))
    assert {r.method for r in first} == {"first"} and {r.method for r in second} == {"second"}
    built = (tmp_path / ENV_LOG).read_text().split()
    assert len(built) == len(set(built))  # no worker built an env twice: the second reused
    assert 2 <= len(built) <= 4  # two tasks, in one or both of the same two workers


def test_a_resumed_evaluation_with_other_settings_is_refused_and_each_run_logged(
    tmp_path, exported
):
    from tacvla.evaluate.runner import RUNS_FILE

    plan = _plan(tasks=("tight_shaft",), conditions=("nominal",), seeds=(100,))
    source, out = PolicySource(checkpoint=exported), tmp_path / "eval"
    evaluate(source, plan, out)
    evaluate(source, replace(plan, seeds=(100, 101), workers=2, videos=1), out)  # same settings
    evaluate(source, plan, out)  # nothing to run: not logged
    runs = json.loads((out / RUNS_FILE).read_text())
    assert [r["episodes"] for r in runs["invocations"]] == [1, 1]
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True)
    assert runs["invocations"][0]["commit"].removesuffix("-dirty") == head.stdout.strip()
    assert runs["invocations"][0]["policy"] == exported
    assert runs["settings"]["free_steps"] is None
    with pytest.raises(ValueError, match="free_steps None there, 1 now"):
        evaluate(source, _with(plan, free_steps=1), out)
    with pytest.raises(ValueError, match="max_steps None there, 5 now"):
        evaluate(source, replace(plan, max_steps=5), out)
    with pytest.raises(ValueError, match="sampling_noise_scale"):
        evaluate(replace(source, sampling_noise_scale=0.0), plan, out)
    assert len(read_records(out / "episodes.jsonl")) == 2  # nothing mixed in
    # records from before runs.json existed: taken as this run's, and stamped
    (out / RUNS_FILE).unlink()
    evaluate(source, _with(plan, free_steps=1), out)
    assert json.loads((out / RUNS_FILE).read_text())["settings"]["free_steps"] == 1
    # a runs.json from before the ensemble's statistic was recorded: the mean, as then
    runs = json.loads((out / RUNS_FILE).read_text())
    del runs["settings"]["statistic"]
    (out / RUNS_FILE).write_text(json.dumps(runs))
    evaluate(source, _with(plan, free_steps=1), out)
    with pytest.raises(ValueError, match="statistic mean there, median now"):
        evaluate(source, _with(plan, free_steps=1, ensemble=0.0, statistic="median"), out)
