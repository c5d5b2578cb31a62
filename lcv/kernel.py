"""The law compiled: lcv/kernel.c, built with the machine's C compiler, for both engines.

``for_task(task, controller)`` gives the batch engine a function ``commands(pos, vel, env, J, P) ->
v (B, |J|, 2)`` [m/s] that computes, row by row in C, bitwise what ``task.command`` computes with
numpy for the view of robots J. ``view_law(task, controller)`` gives a robot's own process the
same C behind lcv.lean.Law's ``command(view)``, on the lean View it builds (no numpy), and
``answer_tick``: a lockstep Tick's bytes read, answered and the Command written in one call. The
three laws are held bitwise equal by tests/test_kernel.py and tests/test_lean.py, the tick reader
and the Command writer to lcv.wire. Either is None, and
numpy (batch) or lcv.lean (a robot) serves, when the kernel cannot: no build (no C compiler,
``cc`` or ``$CC``; a robot never compiles, it loads the build ``python -m lcv.kernel`` or a
launcher made), a measurement or environment the C file does not know, a task that overrides how
it senses or commands, or ``LCV_KERNEL=numpy`` in the environment.

The library is built once per source and compiler flags into ``$XDG_CACHE_HOME/lcv`` (default
``~/.cache/lcv``), under a name with the source's hash, renamed into place whole and checked
against its own recorded hash before it is loaded, so no process loads half a file.
"""

from __future__ import annotations

import ctypes
import functools
import logging
import os
import sys
from array import array
from collections.abc import Callable
from pathlib import Path

from .controller import Controller
from .exact import power_steps
from .files import write_text_atomic
from .lazy import np, sha256
from .lean import Vec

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

    _fields_ = [
        ("n_scalars", ctypes.c_int),
        ("n_vectors", ctypes.c_int),
        ("of_start", _int_p),
        ("of", _int_p),
        ("gain", _dbl_p),
        ("scale", _dbl_p),
        ("kind", _int_p),
        ("pw_k", _int_p),
        ("pw_half", _int_p),
        ("pw_negative", _int_p),
        ("vector_of", _int_p),
        ("perp", _int_p),
        ("law_gain", ctypes.c_double),
        ("top", ctypes.c_double),
        ("renormalise", ctypes.c_int),
        ("goal_stop", ctypes.c_int),
        ("goal_tolerance", ctypes.c_double),
    ]


class _TickContext(ctypes.Structure):
    """kernel.c's tick_ctx_t: one robot's lockstep, laid out for lcv_answer_tick."""

    _fields_ = [
        ("law", ctypes.POINTER(_Law)),
        ("group", ctypes.c_void_p),
        ("goals", ctypes.c_void_p),
        ("P", ctypes.c_void_p),
        ("range", ctypes.c_double),
        ("nn_default", ctypes.c_double),
        ("no_other", ctypes.c_double),
        ("N", ctypes.c_long),
        ("self", ctypes.c_long),
        ("episode", ctypes.c_char_p),
        ("episode_len", ctypes.c_long),
        ("id", ctypes.c_char_p),
        ("id_len", ctypes.c_long),
        ("version", ctypes.c_ulonglong),
        ("schema", ctypes.c_ulonglong),
        ("command", ctypes.c_void_p),
        ("command_cap", ctypes.c_long),
        ("vx", ctypes.c_double),
        ("vy", ctypes.c_double),
        ("px", ctypes.c_double),
        ("py", ctypes.c_double),
        ("tick", ctypes.c_ulonglong),
        ("command_len", ctypes.c_long),
    ]


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "lcv"


def build_path(source: bytes, where: Path) -> Path:
    """Where ``build`` puts (or has put) the build of ``source`` with this machine's compiler."""
    key = sha256(
        b"\0".join(
            [
                source,
                *map(str.encode, _cc()),
                os.uname().machine.encode(),  # (platform.machine())
                *map(str.encode, FLAGS),
            ]
        )
    )
    return where / f"kernel-{key.hexdigest()[:20]}.so"


def _cc() -> list[str]:
    """The C compiler's command: $CC (e.g. "ccache gcc"), else cc."""
    cc = os.environ.get("CC")
    if not cc:
        return ["cc"]
    import shlex  # here: an agent does not otherwise load it

    return shlex.split(cc)


def build(source: bytes, where: Path) -> Path:
    """Compile ``source`` (C) into ``where``/kernel-<hash>.so unless a whole build is there; its
    path. Beside it, ``.sha256`` holds the build's own hash, written first: a build that does not
    match it (torn by a crash, say; loading one could crash the process) is built again. Builds of
    other sources stay (24 kB each: two versions of lcv may run side by side). A
    CalledProcessError or OSError if the compiler fails or is missing (nothing is left behind)."""
    import subprocess  # here: a robot's process loads builds, it never compiles (0.5 MB of its memory)
    import tempfile

    path = build_path(source, where)
    if _whole(path):
        return path
    where.mkdir(mode=0o700, parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".kernel-", dir=where) as tmp:
        out = Path(tmp) / "kernel.so"
        subprocess.run(
            [*_cc(), *FLAGS, "-o", str(out), "-x", "c", "-", "-lm"],
            input=source,
            check=True,
            capture_output=True,
            timeout=120,
        )
        built = out.read_bytes()
    write_text_atomic(_digest_file(path), sha256(built).hexdigest())
    write_text_atomic(path, built)  # fsynced, then renamed into place
    return path


def _digest_file(path: Path) -> Path:
    return path.with_name(path.name + ".sha256")


def _whole(path: Path) -> bool:
    """The build at ``path`` is there and is the one its digest file names."""
    try:
        return sha256(path.read_bytes()).hexdigest() == _digest_file(path).read_text().strip()
    except OSError:
        return False


def load(path: Path) -> ctypes.CDLL:
    """The built library, its entry points typed."""
    lib = ctypes.CDLL(str(path))
    p, n, d, i = ctypes.c_void_p, ctypes.c_long, ctypes.c_double, ctypes.c_int
    lib.lcv_commands.argtypes = [ctypes.POINTER(_Law), n, n, p, n, p, p, p, p, p, p, d, d, d, n, p, p, p, p, p, p]
    lib.lcv_commands.restype = i
    lib.lcv_command_view.argtypes = [
        ctypes.POINTER(_Law),
        d,
        d,
        d,
        d,
        n,
        i,
        d,
        d,
        n,
        p,
        p,
        p,
        n,
        d,
        d,
        d,
        n,
        p,
        p,
        p,
        p,
    ]
    lib.lcv_command_view.restype = i
    lib.lcv_answer_tick.argtypes = [ctypes.POINTER(_TickContext), ctypes.c_char_p, n, d]
    lib.lcv_answer_tick.restype = i
    return lib


def names(lib: ctypes.CDLL) -> tuple[list[str], list[str]]:
    """The scalar and vector measurement names the library knows, in its ids' order."""
    return tuple(
        ctypes.string_at(ctypes.addressof(ctypes.c_char.in_dll(lib, symbol))).decode().split()
        for symbol in ("lcv_scalar_names", "lcv_vector_names")
    )  # type: ignore[return-value]


@functools.cache
def _layout(lib: ctypes.CDLL) -> tuple[dict[str, int], dict[str, int], int]:
    """The library's scalar and vector ids by name, and its most scalars or vectors per controller
    (read once per library)."""
    scalars, vectors = ({n: i for i, n in enumerate(ns)} for ns in names(lib))
    return scalars, vectors, ctypes.c_int.in_dll(lib, "lcv_max_terms").value


def _disabled() -> bool:
    return os.environ.get(ENV, "c") == "numpy"


@functools.cache
def library() -> ctypes.CDLL | None:
    """This machine's build of kernel.c, built now if it is not there yet (the batch engine and
    the launchers), or None (with one warning saying why) if it cannot be built; None without a
    word under LCV_KERNEL=numpy. Loaded as a robot loads it (``prebuilt``)."""
    import subprocess

    if _disabled():
        return None
    try:
        build(SOURCE.read_bytes(), cache_dir())
    except (OSError, subprocess.SubprocessError) as e:
        detail = getattr(e, "stderr", None) or str(e)
        if isinstance(detail, bytes):
            detail = (detail.decode(errors="replace").strip().splitlines() or [""])[-1]
        log.warning(
            "the law runs on numpy in the batch engine and on lcv.lean in robots, several times slower: "
            "the C kernel could not be built (%s); install a C compiler (cc) to speed it up",
            detail,
        )
        return None
    prebuilt.cache_clear()  # (it may have found no build before this one)
    return prebuilt()


@functools.cache
def prebuilt() -> ctypes.CDLL | None:
    """This machine's build of kernel.c if a whole one is there (a robot's own process: it loads
    what ``python -m lcv.kernel``, ``lcv deploy`` or a local launcher built, and never runs a
    compiler), else None; None under LCV_KERNEL=numpy."""
    if _disabled():
        return None
    path = build_path(SOURCE.read_bytes(), cache_dir())
    if not _whole(path):
        return None
    try:
        return load(path)
    except (OSError, AttributeError) as e:  # not loadable here (another machine's build, say)
        log.warning(
            "the C kernel at %s could not be loaded (%s): the law runs on numpy in the batch engine "
            "and on lcv.lean in robots",
            path,
            e,
        )
        return None


def _serves(lib: ctypes.CDLL, task, controller: Controller) -> bool:
    """Whether kernel.c computes this task's law for this controller: a task that senses and
    commands as tasks.base.Task does, whose environment is none or search points, and
    measurements it knows."""
    from .tasks.base import SearchPoints, Task

    env = task.environment
    if (
        (env is not None and type(env) is not SearchPoints)
        or type(task).view is not Task.view
        or type(task).command is not Task.command
    ):
        return False
    scalar_ids, vector_ids, max_terms = _layout(lib)
    return (
        1 <= len(controller.scalars) <= max_terms
        and len(controller.vectors) <= max_terms
        and all(n in scalar_ids for s in controller.scalars for n in s.of)
        and all(v.of in vector_ids for v in controller.vectors)
    )


class _LawStruct:
    """A controller laid out as kernel.c's law_t (``law``; the arrays it points into kept alive
    here), and P as floats in C order (n_vectors x n_scalars)."""

    def __init__(self, lib: ctypes.CDLL, task, controller: Controller) -> None:
        scalar_ids, vector_ids, _ = _layout(lib)
        sc, vc = controller.scalars, controller.vectors
        steps: list[tuple[int, bool, bool]] = []
        for s in sc:
            st = (0, False, False) if s.power == 1.0 else power_steps(s.power)
            assert st is not None, "a Controller's powers are validated multiples of 1/2"
            steps.append(st)
        of_start = [0]
        for s in sc:
            of_start.append(of_start[-1] + len(s.of))
        ints = {
            "of_start": of_start,
            "of": [scalar_ids[n] for s in sc for n in s.of],
            "kind": [1 if s.power < 0 else 2 if s.power != 1.0 else 0 for s in sc],
            "pw_k": [st[0] for st in steps],
            "pw_half": [int(st[1]) for st in steps],
            "pw_negative": [int(st[2]) for st in steps],
            "vector_of": [vector_ids[v.of] for v in vc] or [0],
            "perp": [int(v.perp) for v in vc] or [0],
        }
        self._keep: dict[str, array] = {k: array("i", v) for k, v in ints.items()}
        self._keep.update(
            {"gain": array("d", [float(s.gain) for s in sc]), "scale": array("d", [float(s.scale) for s in sc])}
        )
        tol = task.goal_tolerance_m
        self.law = _Law(
            len(sc),
            len(vc),
            *(
                self._ptr(k)
                for k in (
                    "of_start",
                    "of",
                    "gain",
                    "scale",
                    "kind",
                    "pw_k",
                    "pw_half",
                    "pw_negative",
                    "vector_of",
                    "perp",
                )
            ),
            float(controller.gain),
            float(controller.max_speed_mps),
            int(controller.speed_rule == "renormalise"),
            int(tol is not None and task.goals is not None),
            float(tol) if tol is not None else 0.0,
        )
        self.ref = ctypes.byref(self.law)
        self.P = array("d", [float(x) for row in controller.P for x in row])

    def _ptr(self, name: str):
        a = self._keep[name]
        return ctypes.cast(a.buffer_info()[0], _int_p if a.typecode == "i" else _dbl_p)


Commands = Callable[..., "np.ndarray"]


def for_task(task, controller: Controller, lib: ctypes.CDLL | None = None) -> Commands | None:
    """``commands(pos, vel, env, J, P)`` for this task and controller (see the module docstring), or None
    where the numpy law must serve. ``lib``: a library other than this machine's build (tests)."""
    lib = library() if lib is None else lib
    if lib is None or not _serves(lib, task, controller):
        return None
    return _Commands(lib, task, controller)


class _Commands:
    """The law of one controller for the batch engine, laid out for kernel.c."""

    def __init__(self, lib: ctypes.CDLL, task, controller: Controller) -> None:
        self.lib, self.task, self.shape = lib, task, controller.shape
        self._law = _LawStruct(lib, task, controller)
        self.group = np.ascontiguousarray(task.group_of, dtype=np.int_)
        self.goals = None if task.goals is None else np.ascontiguousarray(task.goals, dtype=float)
        env = task.environment
        self.points = np.ascontiguousarray(env.points_array if env is not None else np.zeros((0, 2)), dtype=float)
        # the addresses kernel.c is given at every call (the arrays are kept alive here)
        self._group_at = self.group.ctypes.data
        self._goals_at = None if self.goals is None else self.goals.ctypes.data
        self._points_at = self.points.ctypes.data

    def __call__(
        self, pos: np.ndarray, vel: np.ndarray, env: dict[str, np.ndarray] | None, J: np.ndarray, P: np.ndarray
    ) -> np.ndarray:
        """Commands (B, |J|, 2) [m/s] of robots J (indices) in every row of the state pos, vel
        (B, N, 2) [m, m/s], env {name: (B, ...)} (None: the initial one), with P (B, m, n); any
        strides (the batch engine's arrays are in Fortran order). Called once per update level:
        what does not change between calls (the law, groups, goals, points) is laid out once."""
        B, N = pos.shape[:2]
        robots = [int(j) for j in J]
        M = self.points.shape[0]
        counters = (env or self.task.environment.initial((B,)))["counters"] if M else None
        # the C reads what these shapes promise: checked here, never past an array's end
        for name, got, expected in (
            ("pos", pos.shape, (B, self.group.shape[0], 2)),
            ("vel", vel.shape, pos.shape),
            ("P", P.shape, (B,) + self.shape),
            ("counters", (B, M) if counters is None else counters.shape, (B, M)),
        ):
            if got != expected:
                raise ValueError(f"the C kernel got {name} of shape {got}, expected {expected}")
        if robots and not (0 <= min(robots) and max(robots) < N):
            raise ValueError(f"robot indices {robots} out of range for {N} robots")
        sensing = self.task.sensing
        out = np.empty((B, len(robots), 2))
        rc = self.lib.lcv_commands(
            self._law.ref,
            B,
            N,
            (ctypes.c_long * len(robots))(*robots),
            len(robots),
            pos.ctypes.data,
            _strides(pos),
            vel.ctypes.data,
            _strides(vel),
            self._group_at,
            self._goals_at,
            float(sensing.range_m),
            float(sensing.nn_default_m),
            float(sensing.no_other_group_distance_m),
            M,
            self._points_at,
            None if counters is None else counters.ctypes.data,
            None if counters is None else _strides(counters),
            P.ctypes.data,
            _strides(P),
            out.ctypes.data,
        )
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


# --- one robot: lcv.lean.Law's command(view), in C ------------------------------------------------
def view_law(task, controller: Controller, lib: ctypes.CDLL | None = None) -> ViewLaw | None:
    """The C kernel's ``command(view)`` for one robot of this task (as lcv.lean.Law.of(controller,
    task.goal_tolerance_m).command), or None where lcv.lean must serve. ``lib``: default the
    machine's build if there is one (``prebuilt``: a robot's process never compiles)."""
    lib = prebuilt() if lib is None else lib
    if lib is None or not _serves(lib, task, controller):
        return None
    return ViewLaw(lib, task, controller)


def _doubles(x) -> array:
    """A sequence of floats as an array('d'), itself if it is one (a received Floats' values)."""
    return x if type(x) is array and x.typecode == "d" else array("d", x)


class ViewLaw:
    """lcv.lean.Law's ``command(view) -> (vx, vy)`` [m/s] through kernel.c (``lcv_command_view``):
    bitwise the lean law's command for every View (tests/test_kernel.py). No numpy."""

    def __init__(self, lib: ctypes.CDLL, task, controller: Controller) -> None:
        self._law = _LawStruct(lib, task, controller)
        self._f = lib.lcv_command_view
        self._ref, self._P = self._law.ref, self._law.P.buffer_info()[0]
        self._groups = array("l", task.group_ids)  # a whole snapshot's nb_group (task.group_ids)
        self._task_groups = task.group_ids
        env = task.environment
        self._task_points = None if env is None else env.points
        self._points = array("d", [] if env is None else [c for pt in env.points for c in pt])
        self._out = array("d", (0.0, 0.0))
        self._out_at = self._out.buffer_info()[0]
        s = task.sensing
        self._sensing = (float(s.range_m), float(s.nn_default_m), float(s.no_other_group_distance_m))
        self._sensing_of = s
        # a lockstep tick read in C (answer_tick): the task's goals, and one robot's context
        goals = task.goal_points
        self._goals = None if goals is None else array("d", [float(c) for g in goals for c in g])
        self._tick_f = lib.lcv_answer_tick
        self._ctx = _TickContext()
        self._ctx.law = ctypes.pointer(self._law.law)  # (self._law keeps the law_t alive)
        self._ctx.group, self._ctx.P = self._groups.buffer_info()[0], self._P
        self._ctx.goals = None if self._goals is None else self._goals.buffer_info()[0]
        self._ctx.range, self._ctx.nn_default, self._ctx.no_other = self._sensing
        from . import wire  # here: the batch engine needs no codec

        self._ctx.schema = wire.SCHEMA  # the ticks' it reads and the commands' it writes
        self._ctx_ref = ctypes.byref(self._ctx)
        self._ctx_for: tuple = ()  # (episode, robot id, n, i, version) the context is laid out for
        self._keep_ctx: tuple = ()  # the strings and the buffer it points into

    def command(self, view) -> tuple[float, float]:
        """The commanded velocity (x, y) [m/s; world frame] of a lean View (ValueError if its
        sequences disagree in length: the C would read past one's end)."""
        g = view.nb_group
        groups = self._groups if g is self._task_groups else array("l", g)
        nb_pos, nb_vel = _doubles(view.nb_pos), _doubles(view.nb_vel)
        n = len(groups)
        if len(nb_pos) != 2 * n or len(nb_vel) != 2 * n:
            raise ValueError(f"a view of {n} candidates has {len(nb_pos)} position and {len(nb_vel)} velocity values")
        points = (
            self._points
            if view.points is self._task_points
            else array("d", [] if view.points is None else [c for pt in view.points for c in pt])
        )
        M = len(points) // 2
        counters = _doubles(view.counters) if M else None
        if counters is not None and len(counters) != M:
            raise ValueError(f"a view of {M} search points has {len(counters)} counters")
        s = view.sensing
        rng, nn_default, no_other = (
            self._sensing
            if s is self._sensing_of
            else (float(s.range_m), float(s.nn_default_m), float(s.no_other_group_distance_m))
        )
        goal = view.goal
        (px, py), (vx, vy) = view.pos, view.vel
        rc = self._f(
            self._ref,
            px,
            py,
            vx,
            vy,
            view.group,
            goal is not None,
            *(goal or (0.0, 0.0)),
            n,
            nb_pos.buffer_info()[0],
            nb_vel.buffer_info()[0],
            groups.buffer_info()[0],
            view.skip,
            rng,
            nn_default,
            no_other,
            M,
            points.buffer_info()[0],
            None if counters is None else counters.buffer_info()[0],
            self._P,
            self._out_at,
        )
        if rc != 0:
            raise MemoryError("the C kernel ran out of memory")
        out = self._out
        return out[0], out[1]

    def answer_tick(
        self, payload: bytes, stamp: float, episode: bytes, rid: bytes, n: int, i: int, version: int
    ) -> tuple[int, Vec, Vec, bytes] | None:
        """Robot i's answer to a lockstep Tick of ``episode`` (its UTF-8) for every robot of an
        n-robot episode, read from the payload's bytes in C: (tick, command (vx, vy) [m/s], the
        robot's position (x, y) [m], the bytes of the Command lcv.wire.encode writes for robot
        ``rid`` with that command, parameter version ``version`` and wall time ``stamp`` [s]). The
        command is what ``command`` gives for the snapshot view of the Tick lcv.wire decodes. None
        where the C does not read it (another layout, episode or count, a value that is not
        finite, ...): decode the payload with lcv.wire, which says what is wrong."""
        if n != len(self._groups):
            return None
        ctx = self._ctx
        if self._ctx_for != (episode, rid, n, i, version):
            self._ctx_for = (episode, rid, n, i, version)
            buf = ctypes.create_string_buffer(160 + len(episode) + len(rid))  # the fields' keys and values fit
            self._keep_ctx = (episode, rid, buf)
            ctx.episode, ctx.episode_len, ctx.id, ctx.id_len = episode, len(episode), rid, len(rid)
            ctx.N, ctx.self, ctx.version = n, i, version
            ctx.command, ctx.command_cap = ctypes.addressof(buf), len(buf)
        rc = self._tick_f(self._ctx_ref, payload, len(payload), stamp)
        if rc == 1:
            return None
        if rc != 0:
            raise MemoryError("the C kernel ran out of memory")
        return ctx.tick, (ctx.vx, ctx.vy), (ctx.px, ctx.py), ctypes.string_at(ctx.command, ctx.command_len)


def main(argv: list[str] | None = None) -> int:
    """``python -m lcv.kernel``: build this machine's kernel (a robot's agents load it)."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m lcv.kernel", description=main.__doc__)
    ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    lib = library()
    if lib is None:
        print("no C kernel: robots run lcv.lean (slower, the same commands)", file=sys.stderr)
        return 1
    print(f"C kernel: {build_path(SOURCE.read_bytes(), cache_dir())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
