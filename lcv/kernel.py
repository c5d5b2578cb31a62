"""The batch engine's compiled law: lcv/kernel.c, built with the machine's C compiler on first use.

``for_task(task, controller)`` gives a function ``commands(pos, vel, env, J, P) -> v (B, |J|, 2)``
[m/s] that computes, row by row in C, bitwise what ``task.command`` computes with numpy for the
view of robots J (tests/test_kernel.py holds the C, lean and numpy laws equal). It is None, and the
batch engine uses numpy, when the kernel cannot serve: no C compiler (``cc``, or ``$CC``), a
measurement or environment the C file does not know, a task that overrides how it senses or
commands, or ``LCV_KERNEL=numpy`` in the environment.

The library is built once per source and compiler flags into ``$XDG_CACHE_HOME/lcv`` (default
``~/.cache/lcv``), under a name with the source's hash, renamed into place whole and checked
against its own recorded hash before it is loaded, so no process loads half a file. Only the
batch engine uses it: a robot's own process runs lcv.lean and needs no compiler.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shlex
import subprocess
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .controller import Controller
from .exact import power_steps
from .files import write_text_atomic

log = logging.getLogger("lcv.kernel")
SOURCE = Path(__file__).with_name("kernel.c")
#: ISO C (so no contraction into fused multiply-adds, on any machine), no fast math: + - * / and
#: sqrt round as IEEE 754 says, as numpy's and Python's do.
FLAGS = ("-O2", "-std=c99", "-ffp-contract=off", "-fno-fast-math", "-fPIC", "-shared")
ENV = "LCV_KERNEL"

_int_p = ctypes.POINTER(ctypes.c_int)
_dbl_p = ctypes.POINTER(ctypes.c_double)


class _Law(ctypes.Structure):
    """kernel.c's law_t."""

    _fields_ = [("n_scalars", ctypes.c_int), ("n_vectors", ctypes.c_int), ("of_start", _int_p), ("of", _int_p),
                ("gain", _dbl_p), ("scale", _dbl_p), ("kind", _int_p), ("pw_k", _int_p), ("pw_half", _int_p),
                ("pw_negative", _int_p), ("vector_of", _int_p), ("perp", _int_p), ("law_gain", ctypes.c_double),
                ("top", ctypes.c_double), ("renormalise", ctypes.c_int), ("goal_stop", ctypes.c_int),
                ("goal_tolerance", ctypes.c_double)]


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "lcv"


def build(source: bytes, where: Path) -> Path:
    """Compile ``source`` (C) into ``where``/kernel-<hash>.so unless a whole build is there; its
    path. Beside it, ``.sha256`` holds the build's own hash, written first: a build that does not
    match it (torn by a crash, say; loading one could crash the process) is built again. Builds of
    other sources stay (24 kB each: two versions of lcv may run side by side). A
    CalledProcessError or OSError if the compiler fails or is missing (nothing is left behind)."""
    cc = shlex.split(os.environ.get("CC") or "cc")  # e.g. CC="ccache gcc"
    key = hashlib.sha256(b"\0".join([source, *map(str.encode, cc), platform.machine().encode(),
                                      *map(str.encode, FLAGS)]))
    path = where / f"kernel-{key.hexdigest()[:20]}.so"
    if _whole(path):
        return path
    where.mkdir(mode=0o700, parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".kernel-", dir=where) as tmp:
        out = Path(tmp) / "kernel.so"
        subprocess.run([*cc, *FLAGS, "-o", str(out), "-x", "c", "-", "-lm"], input=source, check=True,
                       capture_output=True, timeout=120)
        built = out.read_bytes()
    write_text_atomic(_digest_file(path), hashlib.sha256(built).hexdigest())
    write_text_atomic(path, built)  # fsynced, then renamed into place
    return path


def _digest_file(path: Path) -> Path:
    return path.with_name(path.name + ".sha256")


def _whole(path: Path) -> bool:
    """The build at ``path`` is there and is the one its digest file names."""
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest() == _digest_file(path).read_text().strip()
    except OSError:
        return False


def load(path: Path) -> ctypes.CDLL:
    """The built library, its entry point typed."""
    lib = ctypes.CDLL(str(path))
    p, n, d = ctypes.c_void_p, ctypes.c_long, ctypes.c_double
    lib.lcv_commands.argtypes = [ctypes.POINTER(_Law), n, n, p, n, p, p, p, p, p, p, d, d, d, n, p, p, p, p, p, p]
    lib.lcv_commands.restype = ctypes.c_int
    return lib


def names(lib: ctypes.CDLL) -> tuple[list[str], list[str]]:
    """The scalar and vector measurement names the library knows, in its ids' order."""
    return tuple(ctypes.string_at(ctypes.addressof(ctypes.c_char.in_dll(lib, symbol))).decode().split()
                 for symbol in ("lcv_scalar_names", "lcv_vector_names"))  # type: ignore[return-value]


@functools.cache
def _layout(lib: ctypes.CDLL) -> tuple[dict[str, int], dict[str, int], int]:
    """The library's scalar and vector ids by name, and its most scalars or vectors per controller
    (read once per library)."""
    scalars, vectors = ({n: i for i, n in enumerate(ns)} for ns in names(lib))
    return scalars, vectors, ctypes.c_int.in_dll(lib, "lcv_max_terms").value


@functools.cache
def library() -> ctypes.CDLL | None:
    """This machine's build of kernel.c, or None (with one warning saying why) if it cannot be
    built; None without a word under LCV_KERNEL=numpy."""
    if os.environ.get(ENV, "c") == "numpy":
        return None
    try:
        return load(build(SOURCE.read_bytes(), cache_dir()))
    except (OSError, AttributeError, subprocess.SubprocessError) as e:
        detail = getattr(e, "stderr", None) or str(e)
        if isinstance(detail, bytes):
            detail = (detail.decode(errors="replace").strip().splitlines() or [""])[-1]
        log.warning("the batch engine runs its law on numpy, several times slower: the C kernel could not be "
                    "built (%s); install a C compiler (cc) to speed it up", detail)
        return None


Commands = Callable[..., np.ndarray]


def for_task(task, controller: Controller, lib: ctypes.CDLL | None = None) -> Commands | None:
    """``commands(pos, vel, env, J, P)`` for this task and controller (see the module docstring), or None
    where the numpy law must serve. ``lib``: a library other than this machine's build (tests)."""
    from .tasks.base import SearchPoints, Task

    lib = library() if lib is None else lib
    if lib is None:
        return None
    env = task.environment
    if (env is not None and type(env) is not SearchPoints) or type(task).view is not Task.view \
            or type(task).command is not Task.command:
        return None
    scalar_ids, vector_ids, max_terms = _layout(lib)
    if not (1 <= len(controller.scalars) <= max_terms and len(controller.vectors) <= max_terms) \
            or any(n not in scalar_ids for s in controller.scalars for n in s.of) \
            or any(v.of not in vector_ids for v in controller.vectors):
        return None
    return _Commands(lib, task, controller, scalar_ids, vector_ids)


class _Commands:
    """The law of one controller, laid out for kernel.c (its arrays kept alive here)."""

    def __init__(self, lib: ctypes.CDLL, task, controller: Controller, scalar_ids: dict[str, int],
                 vector_ids: dict[str, int]) -> None:
        self.lib, self.task, self.shape = lib, task, controller.shape
        sc, vc = controller.scalars, controller.vectors
        steps: list[tuple[int, bool, bool]] = []
        for s in sc:
            st = (0, False, False) if s.power == 1.0 else power_steps(s.power)
            assert st is not None, "a Controller's powers are validated multiples of 1/2"
            steps.append(st)
        ints: dict[str, list] = {
            "of_start": np.cumsum([0] + [len(s.of) for s in sc]).tolist(),
            "of": [scalar_ids[n] for s in sc for n in s.of],
            "kind": [1 if s.power < 0 else 2 if s.power != 1.0 else 0 for s in sc],
            "pw_k": [st[0] for st in steps], "pw_half": [st[1] for st in steps],
            "pw_negative": [st[2] for st in steps],
            "vector_of": [vector_ids[v.of] for v in vc] or [0], "perp": [v.perp for v in vc] or [0]}
        dbls = {"gain": [s.gain for s in sc], "scale": [s.scale for s in sc]}
        self._keep = {k: np.ascontiguousarray(v, dtype=np.intc) for k, v in ints.items()}
        self._keep.update({k: np.ascontiguousarray(v, dtype=float) for k, v in dbls.items()})
        tol = task.goal_tolerance_m
        self.law = _Law(len(sc), len(vc), *(self._ptr(k) for k in ("of_start", "of", "gain", "scale", "kind", "pw_k",
                                                                  "pw_half", "pw_negative", "vector_of", "perp")),
                        float(controller.gain), float(controller.max_speed_mps),
                        int(controller.speed_rule == "renormalise"), int(tol is not None and task.goals is not None),
                        float(tol) if tol is not None else 0.0)
        self.group = np.ascontiguousarray(task.group_of, dtype=np.int_)
        self.goals = None if task.goals is None else np.ascontiguousarray(task.goals, dtype=float)
        env = task.environment
        self.points = np.ascontiguousarray(env.points_array if env is not None else np.zeros((0, 2)), dtype=float)
        # the addresses kernel.c is given at every call (the arrays are kept alive here)
        self._law_ref = ctypes.byref(self.law)
        self._group_at = self.group.ctypes.data
        self._goals_at = None if self.goals is None else self.goals.ctypes.data
        self._points_at = self.points.ctypes.data

    def _ptr(self, name: str):
        a = self._keep[name]
        return a.ctypes.data_as(_int_p if a.dtype == np.intc else _dbl_p)

    def __call__(self, pos: np.ndarray, vel: np.ndarray, env: dict[str, np.ndarray] | None, J: np.ndarray,
                 P: np.ndarray) -> np.ndarray:
        """Commands (B, |J|, 2) [m/s] of robots J (indices) in every row of the state pos, vel
        (B, N, 2) [m, m/s], env {name: (B, ...)} (None: the initial one), with P (B, m, n); any
        strides (the batch engine's arrays are in Fortran order). Called once per update level:
        what does not change between calls (the law, groups, goals, points) is laid out once."""
        B, N = pos.shape[:2]
        robots = [int(j) for j in J]
        M = self.points.shape[0]
        counters = (env or self.task.environment.initial((B,)))["counters"] if M else None
        # the C reads what these shapes promise: checked here, never past an array's end
        for name, got, expected in (("pos", pos.shape, (B, self.group.shape[0], 2)), ("vel", vel.shape, pos.shape),
                                    ("P", P.shape, (B,) + self.shape),
                                    ("counters", (B, M) if counters is None else counters.shape, (B, M))):
            if got != expected:
                raise ValueError(f"the C kernel got {name} of shape {got}, expected {expected}")
        if robots and not (0 <= min(robots) and max(robots) < N):
            raise ValueError(f"robot indices {robots} out of range for {N} robots")
        sensing = self.task.sensing
        out = np.empty((B, len(robots), 2))
        rc = self.lib.lcv_commands(
            self._law_ref, B, N, (ctypes.c_long * len(robots))(*robots), len(robots), pos.ctypes.data, _strides(pos),
            vel.ctypes.data, _strides(vel), self._group_at, self._goals_at, float(sensing.range_m),
            float(sensing.nn_default_m), float(sensing.no_other_group_distance_m), M, self._points_at,
            None if counters is None else counters.ctypes.data, None if counters is None else _strides(counters),
            P.ctypes.data, _strides(P), out.ctypes.data)
        if rc != 0:
            raise MemoryError("the batch engine's C kernel ran out of memory")
        return out


def _strides(a: np.ndarray):
    """An array's strides in elements, as kernel.c's ``const long *`` (one per layout, reused)."""
    if a.dtype != np.float64:
        raise TypeError(f"the C kernel takes float64 arrays, got {a.dtype}")
    return _element_strides(a.strides)


@functools.lru_cache(maxsize=256)
def _element_strides(strides: tuple[int, ...]):
    return (ctypes.c_long * len(strides))(*(s // 8 for s in strides))
