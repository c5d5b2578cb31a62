"""Results for people and files: values as plain Python (``to_builtin``) and JSON, text for a
person (``human``), and files written whole or not at all. Kept apart from the wire codec, so a
command that only writes results (the Monte Carlo, a report) does not load the message registry."""

from __future__ import annotations

import json
import os
from pathlib import Path

from .lazy import np

_PLAIN = (str, bool, int, float, bytes, type(None))


def to_builtin(x):
    """numpy scalars and arrays to plain Python, for JSON files and logs."""
    if isinstance(x, _PLAIN):
        return x
    if isinstance(x, dict):
        return {str(k): to_builtin(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_builtin(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if hasattr(x, "__array__"):  # numpy's arrays and the wire's Floats
        return np.asarray(x).tolist()
    return x


def human(v) -> str:
    """A value for a person: 6 significant digits (no float noise), n/a for None, yes/no."""
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, dict):
        return ", ".join(f"{k} {human(x)}" for k, x in v.items())
    if isinstance(v, (list, tuple)):
        return ", ".join(human(x) for x in v)
    if not isinstance(v, _PLAIN) and isinstance(v, np.floating):
        return f"{float(v):.6g}"
    return str(v)


def json_text(data, indent: int | None = None) -> str:
    """JSON of plain or numpy data (one line by default)."""
    return json.dumps(to_builtin(data), indent=indent)


def stage_file(path, data: bytes | str, mode: int | None = None) -> Path:
    """``data`` written whole and fsynced to a uniquely named hidden file beside ``path``, with
    ``mode`` (default 0600); ``os.replace`` it over ``path``. A crash leaves at most a hidden file."""
    import tempfile  # here: tempfile (and shutil, bz2, lzma with it) is 0.8 MB of a robot's memory

    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        if mode is not None:
            os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode("utf-8") if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return Path(tmp)


def write_text_atomic(path, text: str | bytes, mode: int | None = None) -> None:
    """Write a file so that a reader, a crash or a second writer never sees half of it: write a
    uniquely named file beside it, fsync, then rename over."""
    tmp = stage_file(path, text, mode)
    try:
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_json(path, data) -> None:
    """A result file (indented JSON), written atomically."""
    write_text_atomic(path, json_text(data, indent=2) + "\n")
