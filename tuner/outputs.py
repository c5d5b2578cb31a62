"""Where a command writes: checked before any work starts, and never over an earlier run.

An explicit ``--out DIR`` that already holds a run's results is refused unless ``--force``; a
default folder that does gets a fresh name (``-2``, ``-3``, ...). A path that is a file, or a
folder that cannot be created or written, is a one-line error naming it.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from lcv.errors import UserError

#: Files whose presence means a folder holds a finished (or running) run.
RESULT_FILES = ("result.json", "summary.json", "report.json", "experiment.json", "tune.json", "trials.jsonl")


def holds_results(path: Path) -> list[str]:
    """The result files in ``path`` (empty if none, or no such folder)."""
    return [f for f in RESULT_FILES if (path / f).exists()] if path.is_dir() else []


def output_dir(out: str | Path | None, default: str | Path, force: bool = False, flag: str = "--out") -> Path:
    """The folder to write into, created and checked writable."""
    if out:
        path = Path(out)
        if path.exists() and not path.is_dir():
            raise UserError(f"{flag} {path}: is a file, not a folder")
        found = holds_results(path)
        if found and not force:
            raise UserError(
                f"{flag} {path}: holds the results of an earlier run ({', '.join(found)}); "
                f"choose another folder or pass --force"
            )
    else:
        base = path = Path(default)
        n = 2
        while holds_results(path) or (path.exists() and not path.is_dir()):
            path = base.with_name(f"{base.name}-{n}")
            n += 1
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-check-", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise UserError(f"{flag} {path}: cannot write there ({e.strerror or e})") from None
    return path
