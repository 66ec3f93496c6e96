"""The `tacvla` command. Thin on purpose: each subcommand lives beside the code it drives
and is imported only when called, so `tacvla serve` never imports MuJoCo and
`tacvla sim` never imports transformers.

Every command starts with `tacvla.threads.process_defaults()`: numpy's BLAS and the software
renderer single-threaded, torch on every core (environment variables the user set win).

Expected failures (a damaged checkpoint, a bad config or dataset, a missing file, a full
disk) end as one line on stderr and exit status 1; `--debug` (anywhere on the command line)
shows the traceback instead. Any other exception is a bug and keeps its traceback."""

from __future__ import annotations

import importlib
import sys

from tacvla.interface import NonFiniteActionError
from tacvla.threads import limit_process_threads, process_defaults

# name -> ("module:function", one-line help). Each function takes argv (list[str]).
COMMANDS: dict[str, tuple[str, str]] = {
    "train": ("tacvla.train:main", "fine-tune a policy on LeRobot v3 datasets"),
    "eval": ("tacvla.evaluate:main", "evaluate a policy on the simulated tasks"),
    "compare": ("tacvla.evaluate.compare:main", "success rates side by side, with exact tests"),
    "seeds": ("tacvla.evaluate.training_seeds:main", "methods across training seeds, exact tests"),
    "benchmark": ("tacvla.benchmark:main", "collect, train and evaluate every method"),
    "collect": ("tacvla.data.collect:main", "record scripted demonstrations (LeRobot v3)"),
    "sim": ("tacvla.sim.cli:main", "render episodes and benchmark the simulator"),
    "serve": ("tacvla.serve.server:main", "serve a policy over the openpi protocol"),
    "bench": ("tacvla.model.bench:main", "model benchmarks (latency)"),
    "tactile": ("tacvla.hardware.cli:main", "read a serial tactile array"),
}


def _usage() -> str:
    lines = ["usage: tacvla <command> [options]", "", "commands:"]
    lines += [f"  {name:<10} {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "`tacvla <command> --help` describes each one; --debug shows tracebacks."]
    return "\n".join(lines)


# What a user can act on: OSError (missing file, permissions, no space), ValueError (bad
# input; CheckpointError and ConfigError included), a model that produced NaN actions.
EXPECTED_ERRORS = (OSError, ValueError, NonFiniteActionError)


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    argv = [arg for arg in argv if arg != "--debug"]
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"tacvla: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        raise SystemExit(2)
    limit_process_threads(process_defaults())  # before a command loads a thread pool
    module_name, function_name = COMMANDS[name][0].split(":")
    command = getattr(importlib.import_module(module_name), function_name)
    try:
        command(rest)
    except EXPECTED_ERRORS as exc:
        if debug:
            raise
        message = " ".join(str(exc).split()) or type(exc).__name__
        print(f"tacvla {name}: {message} (--debug shows the traceback)", file=sys.stderr)
        raise SystemExit(1) from None


if __name__ == "__main__":
    main()
