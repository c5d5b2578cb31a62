"""numpy, loaded on first use, for the modules a robot's own process imports.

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


def lazy_module(name: str) -> ModuleType:
    """The module ``name``, executed when an attribute of it is first read."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec(name)
    if spec is None or spec.loader is None:
        raise ImportError(f"no module named {name!r}")
    spec.loader = importlib.util.LazyLoader(spec.loader)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


if TYPE_CHECKING:
    import numpy as np
else:
    np = lazy_module("numpy")

__all__ = ["np", "lazy_module"]
