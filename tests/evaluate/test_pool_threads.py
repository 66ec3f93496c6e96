"""The 2-worker evaluation pool on the real simulator: each worker runs single-threaded
pools (torch, numpy's OpenBLAS, no llvmpipe rasterizer threads) and the pool finishes.

Before `tacvla.threads`, each worker ran two OpenBLAS threads that busy-waited on each
other in every IK solve and two llvmpipe threads; beside a training job such a pool slowed
10-20x within 16 episodes of 100 steps (the "stall"). This pool runs as many control
steps; its census shows the thread pools that caused it, which a timing would not."""

import json

import pytest
from eval_fakes import CENSUS_DIR_VARIABLE, SCRIPTED, census_sim_env

from tacvla.evaluate import EvalPlan, PolicySource, evaluate

pytest.importorskip("tacvla.sim")  # sets MUJOCO_GL before mujoco loads a GL backend

EPISODES, STEPS = 32, 50  # 1,600 control steps, as many as the stalled pool had run


@pytest.mark.timeout(300)
def test_a_two_worker_pool_runs_single_threaded_workers_to_the_end(tmp_path, monkeypatch):
    census_dir = tmp_path / "census"
    census_dir.mkdir()
    monkeypatch.setenv(CENSUS_DIR_VARIABLE, str(census_dir))
    # The parent's own environment asks for the libraries' defaults: the workers' limits
    # must come from the pool, not from the shell that started the tests.
    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "LP_NUM_THREADS"):
        monkeypatch.delenv(name, raising=False)
    plan = EvalPlan(
        cells=(("tight_shaft", "nominal"),),
        seeds=tuple(range(1_000_000, 1_000_000 + EPISODES)),
        max_steps=STEPS,
        image_size=64,
        workers=2,
        env_factory=census_sim_env,
    )
    policy = SCRIPTED.export(None, tmp_path / "policy")
    records = evaluate(PolicySource(checkpoint=str(policy)), plan, tmp_path / "eval")

    assert sorted(r.seed for r in records) == list(plan.seeds)
    assert all(r.steps == STEPS and r.failure is None for r in records)
    censuses = [json.loads(path.read_text()) for path in census_dir.glob("*.json")]
    assert len(censuses) == 2  # both workers ran episodes
    for census in censuses:
        assert census["openblas"] == 1
        assert census["torch"] == 1
        rasterizers = [name for name in census["threads"] if name.startswith("llvmpipe")]
        assert rasterizers == [], census["threads"]
