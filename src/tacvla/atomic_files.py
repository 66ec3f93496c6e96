"""Files written whole or not at all: through a temporary sibling, then a rename.

Every writer that a crash or a second process must not see half-written goes through
`write_atomic`: dataset files, decode caches, checkpoint manifests, the benchmark's ledgers.
The temporary is the writer's own (a random name), so two processes filling the same file at
once each rename a whole one, the last winning; a fixed name let the first rename take the
other writer's temporary from under it. Temporaries are hidden (a leading dot, which the
checkpoint manifest skips) and end in `TEMPORARY_SUFFIX`, so a cleanup after a crash finds
them with `rglob(f"*{TEMPORARY_SUFFIX}")`.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable
from pathlib import Path

TEMPORARY_SUFFIX = ".partial"


def write_atomic(path: Path, write: Callable[[Path], object], *, durable: bool = False) -> None:
    """Call `write(temporary)` and rename the temporary to `path` (its folder made if
    missing). `durable`: fsync the file before the rename, so the new content survives a
    power loss and not only a kill. A failed write or rename removes its temporary (on a
    full disk that gives the space back), and an `OSError` without a file name gets `path`
    (a full disk names the file it could not write)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}{TEMPORARY_SUFFIX}")
    try:
        write(temporary)
        if durable:
            fsync(temporary)
        os.replace(temporary, path)
    except OSError as exc:
        temporary.unlink(missing_ok=True)
        if exc.filename is None:
            raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc
        raise
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def write_text_atomic(path: Path, text: str, *, durable: bool = False) -> None:
    """`write_atomic` of a text file."""
    write_atomic(path, lambda temporary: temporary.write_text(text), durable=durable)


def fsync(path: Path) -> None:
    """Flush a file or a folder entry to the disk. A rename survives a power loss only once
    the file and the folder entry reach it (a kill -9 alone loses nothing that was written)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
