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


def git_commit(repo: Path = _REPO) -> str:
    """HEAD of the checkout `repo` belongs to (by default the one this package runs from),
    `-dirty` when tracked files outside `results/` differ from it (the numbers then come
    from uncommitted code), or "unknown" outside git. Changed results files do not count:
    a benchmark that has written its own report must not mark its later stages dirty."""

    def git(*args: str) -> str:
        result = subprocess.run(["git", *args], capture_output=True, text=True, cwd=repo)
        return result.stdout.strip() if result.returncode == 0 else ""

    commit = git("rev-parse", "HEAD")
    if not commit:
        return "unknown"
    changed = git(
        "status", "--porcelain", "--untracked-files=no", "--", ":(top)", ":(top,exclude)results"
    )
    return commit + ("-dirty" if changed else "")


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
