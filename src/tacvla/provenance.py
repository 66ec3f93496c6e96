"""Where a result came from: every results file names the commit and command that made it."""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

_REPO = Path(__file__).resolve().parent


def git_commit() -> str:
    """HEAD of the checkout this package runs from, `-dirty` when tracked files differ from
    it (the numbers then come from uncommitted code), or "unknown" outside git."""

    def git(*args: str) -> str:
        result = subprocess.run(["git", *args], capture_output=True, text=True, cwd=_REPO)
        return result.stdout.strip() if result.returncode == 0 else ""

    commit = git("rev-parse", "HEAD")
    if not commit:
        return "unknown"
    return commit + ("-dirty" if git("status", "--porcelain", "--untracked-files=no") else "")


def provenance(command: str | None = None) -> dict[str, str]:
    """{"commit", "command", "date"}; `command` defaults to this process's command line."""
    if command is None:
        command = shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]])
    return {
        "commit": git_commit(),
        "command": command,
        "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def write_result_json(path: str | Path, result: Mapping[str, Any]) -> Path:
    """Write `result` with its provenance to `path` (folders created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({**result, "provenance": provenance()}, indent=2) + "\n")
    return path
