"""What the modules a robot's own process imports use lightly: numpy loaded on first use, and
SHA-256 without OpenSSL.

A robot never touches an array: it runs the lean law (lcv.lean) on floats, and numpy is 14 MB of
an agent's 35 MB budget (bench/bench_memory.py). The modules an agent imports (the wire, the
controller format, the task definitions) also serve the world and the tuner, which do use
arrays, so they name numpy as::

    from lcv.lazy import np

and it loads when one of its attributes is first read: never in an agent (tests/test_lean.py
runs one and checks). ``import numpy`` anywhere else loads it as usual.
"""

from __future__ import annotations

import importlib.util
import sys
from types import ModuleType
from typing import TYPE_CHECKING


class _Missing(ModuleType):
    """A module that is not installed (a robot installs no numpy): an ImportError that says so
    when it is first used, not when the modules naming it are imported."""

    def __getattr__(self, attr: str):
        raise ImportError(
            f"{self.__name__} is not installed, and this part of lcv-swarm needs it "
            f"(a robot's agent does not): pip install {self.__name__}"
        )


def lazy_module(name: str) -> ModuleType:
    """The module ``name``, executed when an attribute of it is first read."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec(name)
    if spec is None or spec.loader is None:
        return _Missing(name)
    spec.loader = importlib.util.LazyLoader(spec.loader)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


if TYPE_CHECKING:
    from hashlib import sha256

    import numpy as np
else:
    np = lazy_module("numpy")
    # The interpreter's own SHA-256 (the same digests): hashlib loads OpenSSL's libcrypto, 3.6 MB
    # of a robot's memory, for the controller digest and the ROS GIDs.
    try:
        from _sha256 import sha256  # CPython 3.11
    except ImportError:
        try:
            from _sha2 import sha256  # CPython 3.12+
        except ImportError:
            from hashlib import sha256

__all__ = ["np", "lazy_module", "sha256"]
