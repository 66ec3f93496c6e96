"""Threads per process: one set of limits, applied where a process starts.

Three thread pools live in every process that simulates or runs a policy, and on a small
machine they fight over the cores:

- numpy's OpenBLAS. The simulator's controller solves a 6 x 6 system per IK update; with
  two OpenBLAS threads LAPACK's getrf splits even that over both and the two threads
  busy-wait on each other with `sched_yield`. When a core is taken (a second evaluation
  worker, a training job), one waits for the other to be scheduled: episodes ran 3-20x
  slower in a 2-worker pool beside one torch process, and `py-spy dump` showed both
  workers' main threads in `sched_yield <- inner_thread <- np.linalg.solve`
  (`CartesianController._dq`) in 11 of 12 samples. That was the evaluation "stall".
- llvmpipe, MuJoCo's software EGL renderer: `LP_NUM_THREADS` rasterizer threads (default:
  one per core) that the rendering thread hands each 96 px frame to and waits for. At 0 it
  rasterizes in the calling thread, with the same pixels and the same CPU time, and no
  hand-off to miss a time slice.
- torch's intra-op (OpenMP) threads, which spin after each parallel region.

`limit_process_threads` sets all three for the calling process (at runtime, for libraries
already loaded) and for the processes it starts later (environment variables, read when a
library loads). Call it first thing where a process starts: the `tacvla` command does it,
evaluation workers, `tacvla collect`, and training's data-loading workers.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# OpenBLAS's setter, by build: plain, numpy's 64-bit-int wheel, scipy-openblas.
_OPENBLAS_SETTERS = (
    "openblas_set_num_threads",
    "openblas_set_num_threads64_",
    "scipy_openblas_set_num_threads64_",
)
_OPENBLAS_GETTERS = tuple(name.replace("_set_", "_get_") for name in _OPENBLAS_SETTERS)


@dataclass(frozen=True)
class ThreadLimits:
    """Threads one process may use. None leaves a pool at its library's default."""

    torch: int | None = 1  # intra-op threads (OMP_NUM_THREADS, MKL_NUM_THREADS)
    blas: int | None = 1  # numpy's OpenBLAS (OPENBLAS_NUM_THREADS)
    render: int | None = 0  # llvmpipe rasterizer threads (LP_NUM_THREADS; 0: none)

    def environment(self) -> dict[str, str | None]:
        """The variables that carry these limits into a process started later (None: unset,
        the library's default)."""

        def text(value: int | None) -> str | None:
            return None if value is None else str(value)

        return {
            "OMP_NUM_THREADS": text(self.torch),
            "MKL_NUM_THREADS": text(self.torch),
            "OPENBLAS_NUM_THREADS": text(self.blas),
            "LP_NUM_THREADS": text(self.render),
        }


def available_cores() -> int:
    """Cores this process may run on (its affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def process_defaults() -> ThreadLimits:
    """The limits of a process that runs alone (the `tacvla` command): torch on every core
    unless OMP_NUM_THREADS says otherwise, OpenBLAS and llvmpipe as the environment says or
    else single-threaded. A variable the user set wins."""

    def from_env(name: str, default: int) -> int:
        value = os.environ.get(name, "")
        return int(value) if value.isdigit() else default

    return ThreadLimits(
        torch=from_env("OMP_NUM_THREADS", available_cores()),
        blas=from_env("OPENBLAS_NUM_THREADS", 1),
        render=from_env("LP_NUM_THREADS", 0),
    )


def limit_process_threads(limits: ThreadLimits = ThreadLimits()) -> None:
    """Apply `limits` to this process and, through the environment, to its children.

    Runtime calls reach torch and an OpenBLAS already loaded; llvmpipe reads LP_NUM_THREADS
    once, when a process creates its first GL context, so call this before the first
    `mujoco.Renderer`."""
    for name, value in limits.environment().items():
        if value is not None:
            os.environ[name] = value
    if limits.torch is not None and "torch" in sys.modules:
        import torch

        torch.set_num_threads(limits.torch)
    if limits.blas is not None:
        for setter in _openblas_functions(_OPENBLAS_SETTERS):
            setter(limits.blas)


@contextlib.contextmanager
def child_environment(
    limits: ThreadLimits, extra: Mapping[str, str | None] | None = None
) -> Iterator[None]:
    """Processes started inside the block (a spawned pool) load their libraries with
    `limits` and see the `extra` variables (None: unset); this process's environment is
    restored afterwards."""
    variables = {**limits.environment(), **(extra or {})}
    saved = {name: os.environ.get(name) for name in variables}
    try:
        for name, value in variables.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def cpu_budget() -> int:
    """The threads this process should keep busy: torch's intra-op count where torch is
    loaded, else OMP_NUM_THREADS, else every core. Other pools that do CPU work (video
    decoding) size themselves by it."""
    if "torch" in sys.modules:
        import torch

        return torch.get_num_threads()
    value = os.environ.get("OMP_NUM_THREADS", "")
    return int(value) if value.isdigit() and int(value) > 0 else available_cores()


def openblas_threads() -> int | None:
    """Threads the loaded OpenBLAS will use (None when no OpenBLAS is loaded)."""
    getters = _openblas_functions(_OPENBLAS_GETTERS)
    return max(getter() for getter in getters) if getters else None


def thread_names(pid: int | str = "self") -> Counter[str]:
    """How many threads of each name a process runs (Linux: /proc), e.g. `llvmpipe-0`."""
    tasks = Path(f"/proc/{pid}/task")
    return Counter((task / "comm").read_text().strip() for task in tasks.iterdir())


def _openblas_functions(names: tuple[str, ...]) -> list[Callable[..., Any]]:
    # The OpenBLAS libraries mapped into this process (numpy's wheel bundles its own).
    maps = Path("/proc/self/maps")
    if not maps.exists():
        return []
    paths = {
        line.split()[-1]
        for line in maps.read_text().splitlines()
        if "openblas" in line.rsplit("/", 1)[-1].lower() and ".so" in line
    }
    found: list[Callable[..., Any]] = []
    for path in sorted(paths):
        library = ctypes.CDLL(path)  # already loaded: returns the same handle
        for name in names:
            function = getattr(library, name, None)
            if function is not None:
                function.restype = ctypes.c_int if "_get_" in name else None
                found.append(function)
                break
    return found
