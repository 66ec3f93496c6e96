"""`tacvla.threads`: the limits reach an OpenBLAS already loaded, torch, and the environment
that child processes start with; the `tacvla` command applies them first."""

import os
import subprocess
import sys

import numpy  # noqa: F401  (loads numpy's OpenBLAS before the limits are applied)
import pytest

from tacvla.threads import (
    ThreadLimits,
    child_environment,
    limit_process_threads,
    openblas_threads,
    process_defaults,
)

LIMIT_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "LP_NUM_THREADS")


def _run(code: str, **env: str) -> str:
    clean = {k: v for k, v in os.environ.items() if k not in LIMIT_VARIABLES}
    result = subprocess.run(
        [sys.executable, "-c", code], env={**clean, **env}, capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    return result.stdout.strip()


def test_limits_reach_a_loaded_openblas_torch_and_the_environment():
    if openblas_threads() is None:
        pytest.skip("numpy is not built on OpenBLAS here")
    code = (
        "import os, numpy, torch\n"
        "from tacvla.threads import ThreadLimits, limit_process_threads, openblas_threads\n"
        "limit_process_threads(ThreadLimits(torch=1, blas=1, render=0))\n"
        "print(openblas_threads(), torch.get_num_threads(),"
        " os.environ['OPENBLAS_NUM_THREADS'], os.environ['LP_NUM_THREADS'])"
    )
    after, torch_threads, blas_env, render_env = _run(code).split()
    assert (after, torch_threads, blas_env, render_env) == ("1", "1", "1", "0")


def test_child_environment_applies_inside_and_restores_after(monkeypatch):
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "4")
    monkeypatch.delenv("LP_NUM_THREADS", raising=False)
    with child_environment(ThreadLimits(torch=1, blas=None, render=0)):
        assert os.environ["OMP_NUM_THREADS"] == "1" and os.environ["LP_NUM_THREADS"] == "0"
        assert "OPENBLAS_NUM_THREADS" not in os.environ  # None: the library's default
    assert os.environ["OPENBLAS_NUM_THREADS"] == "4"
    assert "LP_NUM_THREADS" not in os.environ


def test_process_defaults_keep_what_the_user_set(monkeypatch):
    for name in LIMIT_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    defaults = process_defaults()
    assert (defaults.blas, defaults.render) == (1, 0) and defaults.torch == len(
        os.sched_getaffinity(0)
    )
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    monkeypatch.setenv("LP_NUM_THREADS", "2")
    assert process_defaults() == ThreadLimits(torch=3, blas=1, render=2)


def test_the_tacvla_command_limits_its_process_before_a_subcommand_runs():
    code = (
        "import sys, tacvla.cli\n"
        "from tacvla.threads import openblas_threads\n"
        "tacvla.cli.COMMANDS['probe'] = ('builtins:len', '')\n"
        "tacvla.cli.main(['probe'])\n"
        "import os; print(os.environ['OPENBLAS_NUM_THREADS'], os.environ['LP_NUM_THREADS'],"
        " openblas_threads())"
    )
    blas_env, render_env, blas = _run(code).split()
    assert (blas_env, render_env) == ("1", "0")
    assert blas in ("1", "None")


def test_limit_process_threads_leaves_unset_pools_alone(monkeypatch):
    monkeypatch.setenv("LP_NUM_THREADS", "2")
    limit_process_threads(ThreadLimits(torch=None, blas=None, render=None))
    assert os.environ["LP_NUM_THREADS"] == "2"
