"""Every message of lcv-swarm: frozen dataclasses, encoded with msgpack, schema-versioned.

A payload is a msgpack map ``{"schema": SCHEMA, "type": <name>, <fields>...}``. Arrays travel as
``{"shape": [...], "f8": <little-endian float64 bytes>}`` so they round-trip exactly. Units are SI,
the frame is the world frame. ``decode`` checks the schema, the type and every field, and raises
``WireError`` naming the key and the field; nothing else in the code base touches raw bytes.
"""

from __future__ import annotations

import math
import sys
import threading
from array import array
from collections.abc import Callable
from dataclasses import MISSING, dataclass, field, fields
from typing import Any, TypeVar, dataclass_transform

import msgpack

from .errors import WireError
from .lazy import np

SCHEMA = 3  # 2: environments as named arrays, scenarios in episodes; 3: poses carry yaw
MAX_ARRAY_ELEMENTS = 10_000_000
_local = threading.local()  # per-thread msgpack packer (encode)


# --- field converters: raise ValueError / TypeError with a short reason ----------------------------
def _fast(check: str, value: str = "x") -> Callable[[Callable], Callable]:
    """Give a converter a fast path for the message builders (``_compile_builder``): where the
    expression ``check`` on the received value ``x`` holds, the converter would return ``value``
    (an expression on x) and is not called; anything else goes through the converter, which
    decides (and names what is wrong). A fast path may accept less than its converter, never more
    (tests/test_wire.py holds every builder to the plain converters)."""

    def attach(conv: Callable) -> Callable:
        conv.fast = (check, value)  # type: ignore[attr-defined]
        return conv

    return attach


@_fast("type(x) is str")
def _str(x) -> str:
    if not isinstance(x, str):
        raise TypeError(f"expected a string, got {type(x).__name__}")
    return x


@_fast("type(x) is int")
def _int(x) -> int:
    if isinstance(x, bool) or not isinstance(x, int):
        raise TypeError(f"expected an integer, got {type(x).__name__}")
    return x


@_fast("type(x) is float and isfinite(x)")
def _float(x) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise TypeError(f"expected a number, got {type(x).__name__}")
    if not math.isfinite(x):
        raise ValueError(f"{x} is not finite")
    return float(x)


#: Versions and ticks are non-negative 63-bit integers (so every peer's int64 holds them).
MAX_COUNTER = 2**63 - 1
#: Positions beyond this are not a robot's [m]; stamps beyond MAX_STAMP are not a tick.
MAX_POSITION_M = 1e7
MAX_STAMP = 2.0**53


@_fast("type(x) is int and 0 <= x <= MAX_COUNTER")
def _counter(x) -> int:
    v = _int(x)
    if not 0 <= v <= MAX_COUNTER:
        raise ValueError(f"{v} is not a non-negative 63-bit integer")
    return v


@_fast("type(x) is int and -1 <= x <= MAX_COUNTER")
def _tick(x) -> int:
    """A tick, or -1 for 'none yet'."""
    v = _int(x)
    if not -1 <= v <= MAX_COUNTER:
        raise ValueError(f"{v} is not a tick (-1 .. 2^63-1)")
    return v


@_fast("type(x) is float and -1.0 <= x <= MAX_STAMP")
def _stamp(x) -> float:
    v = _float(x)
    if not -1.0 <= v <= MAX_STAMP:
        raise ValueError(f"{v} is not a stamp (-1 .. 2^53)")
    return v


@_fast(
    "(type(x) is list or type(x) is tuple) and len(x) == 2 and type(x[0]) is float "
    "and type(x[1]) is float and abs(x[0]) <= MAX_POSITION_M and abs(x[1]) <= MAX_POSITION_M",
    "(x[0], x[1])",
)
def _position(x) -> tuple[float, float]:
    p = _vec2(x)
    if max(abs(p[0]), abs(p[1])) > MAX_POSITION_M:
        raise ValueError(f"{p} is farther than {MAX_POSITION_M:g} m from the origin")
    return p


@_fast("type(x) is bool")
def _bool(x) -> bool:
    if not isinstance(x, bool):
        raise TypeError(f"expected true/false, got {type(x).__name__}")
    return x


@_fast(
    "(type(x) is list or type(x) is tuple) and len(x) == 2 and type(x[0]) is float "
    "and type(x[1]) is float and isfinite(x[0]) and isfinite(x[1])",
    "(x[0], x[1])",
)
def _vec2(x) -> tuple[float, float]:
    if not isinstance(x, (list, tuple)) or len(x) != 2:
        raise ValueError("expected [x, y]")
    return (_float(x[0]), _float(x[1]))


class Floats:
    """A float64 array as a robot receives it, without numpy: ``shape`` and ``values``, the
    elements flat in C order (an ``array('d')``). ``np.asarray(x)`` views it as an array."""

    __slots__ = ("shape", "values")

    def __init__(self, shape: tuple[int, ...], values: array):
        self.shape, self.values = shape, values

    def __array__(self, dtype=None, copy=None):
        a = np.frombuffer(self.values, dtype=float).reshape(self.shape)
        return a if dtype is None else a.astype(dtype)

    def __repr__(self) -> str:
        return f"Floats(shape={self.shape}, values={self.values.tolist()})"

    def __eq__(self, other) -> bool:
        return isinstance(other, Floats) and self.shape == other.shape and self.values == other.values

    __hash__ = None  # type: ignore[assignment]  # (mutable values)


def _array_parts(x) -> tuple[tuple[int, ...], bytes]:
    """The shape and little-endian float64 bytes of an encoded array, checked."""
    if not isinstance(x, dict) or len(x) != 2 or "shape" not in x or "f8" not in x:
        raise TypeError("expected an array {shape, f8}")
    shape = x["shape"]
    if not isinstance(shape, list):
        raise TypeError("expected an array shape [n, ...]")
    shape = tuple(map(_int, shape))
    size = math.prod(shape)
    if (shape and min(shape) < 0) or size > MAX_ARRAY_ELEMENTS:
        raise ValueError(f"bad array shape {shape}")
    data = x["f8"]
    if not isinstance(data, bytes) or len(data) != 8 * size:
        raise ValueError(f"array data does not match shape {shape}")
    return shape, data


def _array(x) -> np.ndarray:
    shape, data = _array_parts(x)
    arr = np.frombuffer(data, dtype="<f8").reshape(shape)
    if not np.isfinite(arr).all():
        raise ValueError("array has a non-finite value")
    return arr


#: For the builders' fast paths (``_fast``): the bytes of a received array are this host's floats.
LITTLE_ENDIAN = sys.byteorder == "little"


@_fast(
    "type(x) is dict and len(x) == 2 and type(s := x.get('shape')) is list and len(s) == 2 "
    "and type(s[0]) is int and type(s[1]) is int and s[0] >= 0 and s[1] >= 0 "
    "and s[0] * s[1] <= MAX_ARRAY_ELEMENTS and type(f := x.get('f8')) is bytes and len(f) == 8 * s[0] * s[1] "
    "and LITTLE_ENDIAN and isfinite(sum(a := array('d', f)))",
    "Floats((s[0], s[1]), a)",
)
def _floats(x) -> Floats:
    """An array for a robot: Floats, checked finite without numpy. (Fast path: a 2-D array whose
    values sum to a finite number, on a little-endian host: a snapshot's pos and vel.)"""
    shape, data = _array_parts(x)
    values = array("d", data)
    if not LITTLE_ENDIAN:
        values.byteswap()
    if not math.isfinite(sum(values)) and not all(map(math.isfinite, values)):  # sum: one pass if all finite
        raise ValueError("array has a non-finite value")
    return Floats(shape, values)


def _named(conv: Callable) -> Callable:
    def convert(x) -> dict:
        if not isinstance(x, dict) or not all(isinstance(k, str) for k in x):
            raise TypeError("expected a map of named arrays")
        return {k: conv(v) for k, v in x.items()}

    convert.__name__ = f"named_{conv.__name__}"
    return convert


_arrays = _named(_array)
_floats_map = _named(_floats)


def _scalar_value(x):
    if isinstance(x, float) and not math.isfinite(x):
        raise ValueError(f"{x} is not finite")
    if not isinstance(x, (bool, int, float, str)):
        raise TypeError(f"expected a number, string or bool, got {type(x).__name__}")
    return x


def _values(x) -> dict:
    if not isinstance(x, dict) or not all(isinstance(k, str) for k in x):
        raise TypeError("expected a map with string keys")
    return {k: _scalar_value(v) for k, v in x.items()}


def _dict(x) -> dict:
    if not isinstance(x, dict) or not all(isinstance(k, str) for k in x):
        raise TypeError("expected a map with string keys")
    return x


def _optional(conv: Callable) -> Callable:
    def convert(x):
        return None if x is None else conv(x)

    convert.__name__ = f"optional_{conv.__name__}"
    convert.inner = conv  # type: ignore[attr-defined]  # (for property-based tests)
    return convert


def _tuple_of(conv: Callable) -> Callable:
    def convert(x):
        if not isinstance(x, (list, tuple)):
            raise TypeError("expected a list")
        return tuple(conv(v) for v in x)

    convert.__name__ = f"tuple_of_{conv.__name__}"
    convert.inner = conv  # type: ignore[attr-defined]
    return convert


def _default(x):
    """What msgpack cannot pack by itself (it packs str, int, float, bool, bytes, None, tuples,
    lists and dicts, float subclasses such as numpy's float64 included): a nested message, an
    array (Floats or numpy's), a numpy scalar. numpy is not touched (nor loaded, in a robot) for
    the rest."""
    if hasattr(x, "TYPE"):  # a nested message
        return {"schema": SCHEMA, "type": x.TYPE, **x.__dict__}
    if isinstance(x, Floats):
        values = x.values
        if not LITTLE_ENDIAN:
            values = array("d", values)
            values.byteswap()
        return {"shape": list(x.shape), "f8": values.tobytes()}
    if isinstance(x, np.ndarray):
        return {"shape": list(x.shape), "f8": np.ascontiguousarray(x, dtype="<f8").tobytes()}
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"cannot encode a {type(x).__name__}")


_M = TypeVar("_M")
MESSAGES: dict[str, Any] = {}
CONVERTERS: dict[type, dict[str, Callable]] = {}
FIELDS: dict[type, tuple] = {}  # dataclasses.fields of each message, computed once
BUILDERS: dict[type, Callable[[dict, str], Any]] = {}  # compiled per message (_compile_builder)


@dataclass_transform(frozen_default=True, field_specifiers=(field,))
def message(name: str, **converters: Callable) -> Callable[[type[_M]], type[_M]]:
    """Register a dataclass as a wire message with a converter per field."""

    def register(cls: type[_M]) -> type[_M]:
        cls = dataclass(frozen=True)(cls)
        missing = {f.name for f in fields(cls)} ^ set(converters)  # type: ignore[arg-type]
        if missing:
            raise TypeError(f"message {name}: converters and fields differ: {missing}")
        if hasattr(cls, "__post_init__"):  # the compiled decoder does not call __init__
            raise TypeError(f"message {name}: a message is plain data (no __post_init__)")
        cls.TYPE = name  # type: ignore[attr-defined]
        MESSAGES[name] = cls
        CONVERTERS[cls] = converters
        FIELDS[cls] = fields(cls)  # type: ignore[arg-type]
        BUILDERS[cls] = _compile_builder(cls, name, FIELDS[cls], converters)
        return cls

    return register


def fast_path_names() -> dict[str, Any]:
    """What a fast-path expression (``_fast``) may name, besides ``x``."""
    return {
        "isfinite": math.isfinite,
        "array": array,
        "Floats": Floats,
        "LITTLE_ENDIAN": LITTLE_ENDIAN,
        "MAX_COUNTER": MAX_COUNTER,
        "MAX_STAMP": MAX_STAMP,
        "MAX_POSITION_M": MAX_POSITION_M,
        "MAX_ARRAY_ELEMENTS": MAX_ARRAY_ELEMENTS,
    }


def _compile_builder(cls: type, name: str, flds: tuple, converters: dict[str, Callable]) -> Callable:
    """``build(body, key) -> message``: each field of ``cls`` from ``body`` through its converter,
    defaults for absent optional fields, WireError naming the key and the field for a missing or
    bad one. Generated once per message class (as dataclasses generate ``__init__``), so that a
    decode runs straight-line code: no loop over fields, a converter's fast path inline (``_fast``),
    and the instance filled without the frozen ``__init__``'s per-field ``object.__setattr__`` (a
    message has no ``__post_init__``)."""
    env: dict[str, Any] = {
        "WireError": WireError,
        "new": object.__new__,
        "cls": cls,
        "MISSING": MISSING,
        **fast_path_names(),
    }
    lines = ["def build(body, key):", "    get = body.get", "    try:"]
    for i, f in enumerate(flds):
        env[f"c{i}"] = converters[f.name]
        fast = getattr(converters[f.name], "fast", None)
        convert = f"{fast[1]} if {fast[0]} else c{i}(x)" if fast else f"c{i}(x)"
        if f.default is MISSING and f.default_factory is MISSING:
            absent = f"raise WireError(f\"{{key}}: {name} is missing field '{f.name}'\")"
        else:
            env[f"d{i}"] = f.default if f.default is not MISSING else f.default_factory
            absent = f"v{i} = d{i}" if f.default is not MISSING else f"v{i} = d{i}()"
        lines += [
            f"        field, x = {f.name!r}, get({f.name!r}, MISSING)",
            "        if x is MISSING:",
            f"            {absent}",
            "        else:",
            f"            v{i} = {convert}",
        ]
    lines += [
        "    except (TypeError, ValueError) as e:",
        f"        raise WireError(f\"{{key}}: {name} field '{{field}}': {{e}}\") from None",
        "    m = new(cls)",
        "    m.__dict__.update(" + ", ".join(f"{f.name}=v{i}" for i, f in enumerate(flds)) + ")",
        "    return m",
    ]
    exec("\n".join(lines), env)  # noqa: S102 - source built above from field names only
    return env["build"]


# --- the messages --------------------------------------------------------------------------------
@_fast("type(x) is float and -4.0 <= x <= 4.0")
def _yaw(x) -> float:
    v = _float(x)
    if not -4.0 <= v <= 4.0:
        raise ValueError(f"{v} is not a heading in (-pi, pi]")
    return v


@message("pose", id=_str, stamp=_stamp, pos=_position, vel=_vec2, group=_int, yaw=_yaw)
class Pose:
    """A robot's pose [world frame]. stamp: the world tick it belongs to. pos [m], vel [m/s],
    yaw: heading [rad, (-pi, pi], counter-clockwise from +x] (0 for simulated holonomic robots,
    which have none; motion capture measures it)."""

    id: str
    stamp: float
    pos: tuple[float, float]
    vel: tuple[float, float]
    group: int = 0
    yaw: float = 0.0


@message("command", id=_str, episode=_str, tick=_tick, vel=_vec2, version=_counter, stamp=_float, realtime=_bool)
class Command:
    """A robot's commanded velocity [m/s; world frame] for ``tick`` of ``episode`` (lockstep: the
    tick asked for; real time: the world tick of the pose it used, -1 if none), computed with
    parameter version ``version`` at wall time ``stamp`` [s]."""

    id: str
    episode: str
    tick: int
    vel: tuple[float, float]
    version: int
    stamp: float
    realtime: bool = False


SENSING = ("robots", "world")


def _sensing(x) -> str:
    if x not in SENSING:
        raise ValueError(f"expected one of {SENSING}")
    return x


# (a field called "order" reads to type checkers as dataclass_transform's own option)
@message(
    "episode",
    episode=_str,
    task=_str,
    order=_str,  # type: ignore[literal-required]
    steps=_int,
    ids=_tuple_of(_str),
    controller=_optional(_dict),
    version=_counter,
    realtime=_bool,
    rate_hz=_float,
    scenario=_values,
    sensing=_sensing,
    pos=_optional(_floats),
)
class Episode:
    """An episode announced by the world. ids: robots in update order. controller: a params
    table (see lcv.config) to run, or None for each agent's launch parameters (lockstep); real
    time keeps whatever each robot runs. scenario: the task's parameter values (a robot built
    with other values refuses the episode). sensing (real time): "robots", each robot hears its
    neighbours' own poses (the default), or "world", the world sends every pose in one Snapshot
    per tick (a motion-capture lab, where every pose comes from one place anyway). pos (real
    time, robots sensing): where the world has each robot as it announces, (N, 2) [m], or None;
    a robot subscribes to the cells around its row before it answers, so a run does not start
    with every robot subscribing at once. Only a hint: a robot follows its own pose."""

    episode: str
    task: str
    order: str
    steps: int
    ids: tuple[str, ...]
    controller: dict | None
    version: int
    realtime: bool
    rate_hz: float
    scenario: dict = field(default_factory=dict)
    sensing: str = "robots"
    pos: np.ndarray | Floats | None = None


@message("ready", id=_str, episode=_str, version=_counter, instance=_str, error=_optional(_str))
class Ready:
    """A robot has loaded an episode (or could not: ``error``)."""

    id: str
    episode: str
    version: int
    instance: str
    error: str | None = None


@message(
    "tick", episode=_str, tick=_counter, robots=_optional(_tuple_of(_str)), pos=_floats, vel=_floats, env=_floats_map
)
class Tick:
    """Lockstep tick: the robots asked to answer (None: all) and the snapshot they sense.
    pos, vel (N, 2) in the episode's id order; env: the task's environment state as named
    arrays (e.g. search-point ``counters`` (M,)), empty without an environment. Sent as arrays,
    received as Floats (a robot has no numpy)."""

    episode: str
    tick: int
    robots: tuple[str, ...] | None
    pos: np.ndarray | Floats
    vel: np.ndarray | Floats
    env: dict = field(default_factory=dict)


@message("snapshot", tick=_counter, pos=_floats, vel=_floats, yaw=_floats, fresh=_tuple_of(_bool), env=_floats_map)
class Snapshot:
    """Real time with the world sensing: every robot's pose at world tick ``tick``, in the
    episode's id order: pos, vel (N, 2) [m, m/s], yaw (N,) [rad]; fresh (N,): whether a robot's
    pose may be used (motion capture: not stale, plausible); env: the environment's arrays.
    Sent as arrays, received as Floats."""

    tick: int
    pos: np.ndarray | Floats
    vel: np.ndarray | Floats
    yaw: np.ndarray | Floats
    fresh: tuple[bool, ...]
    env: dict = field(default_factory=dict)


@message(
    "run",
    task=_str,
    order=_str,  # type: ignore[literal-required]
    seed=_counter,
    steps=_optional(_counter),
    controller=_optional(_dict),
    timeout_s=_float,
    switches=_tuple_of(_tuple_of(lambda x: x)),
)
class RunRequest:
    """Ask the world to run one lockstep episode. switches: ((tick, params table), ...)."""

    task: str
    order: str
    seed: int
    steps: int | None
    controller: dict | None
    timeout_s: float
    switches: tuple = ()


@message(
    "run_reply",
    ok=_bool,
    error=_optional(_str),
    robot=_optional(_str),
    pos=_optional(_array),
    vel=_optional(_array),
    env=_arrays,
    terms=_dict,
    wall_s=_float,
    versions=_tuple_of(_tuple_of(_int)),
    clamped=_tuple_of(_int),
)
class RunReply:
    """Result of a RunRequest. pos, vel (T+1, N, 2); env: name -> (T+1, ...) environment state;
    terms: name -> per-tick list. On failure: ok False, error says what, robot names the robot
    at fault. versions: ((tick, robot index, parameter version), ...) as applied.
    clamped: per robot, commands the world slowed to the task's top speed."""

    ok: bool
    error: str | None
    robot: str | None
    pos: np.ndarray | None
    vel: np.ndarray | None
    env: dict
    terms: dict
    wall_s: float
    versions: tuple = ()
    clamped: tuple = ()

    @classmethod
    def failed(cls, error: str, robot: str | None = None, wall_s: float = 0.0) -> RunReply:
        return cls(ok=False, error=error, robot=robot, pos=None, vel=None, env={}, terms={}, wall_s=wall_s)


@message("env", stamp=_float, arrays=_floats_map)
class Env:
    """The task's environment state in real time, as named arrays (e.g. ``counters`` (M,)); sent
    as arrays, received as Floats."""

    stamp: float
    arrays: dict


@message(
    "params",
    version=_counter,
    controller=_dict,
    robots=_optional(_tuple_of(_str)),
    group=_optional(_int),
    at_tick=_optional(_counter),
    at_time=_optional(_float),
)
class ParamsUpdate:
    """A parameter update: a params table (P alone, or a whole controller), its target (all when
    robots and group are None) and when to apply it (at once when at_tick and at_time are None;
    at_time is wall-clock seconds since the epoch)."""

    version: int
    controller: dict
    robots: tuple[str, ...] | None = None
    group: int | None = None
    at_tick: int | None = None
    at_time: float | None = None


ACK_STATES = ("applied", "scheduled", "rejected")


def _ack_state(x) -> str:
    if x not in ACK_STATES:
        raise ValueError(f"expected one of {ACK_STATES}")
    return x


@message(
    "ack",
    id=_str,
    version=_counter,
    state=_ack_state,
    reason=_optional(_str),
    running=_counter,
    digest=_str,
    tick=_optional(_tick),
)
class Ack:
    """A robot's answer to parameter update ``version``: applied (at ``tick`` in lockstep),
    scheduled (for ``tick``), or rejected with ``reason`` (it keeps what it had). ``running``
    and ``digest``: the version and controller digest in force after the answer."""

    id: str
    version: int
    state: str
    reason: str | None
    running: int
    digest: str
    tick: int | None = None


def _update(x) -> ParamsUpdate:
    if not isinstance(x, dict):
        raise TypeError("expected a params message")
    return decode(msgpack.packb(x, use_bin_type=True), "params/state", ParamsUpdate)


@message("params_state", updates=_tuple_of(_update))
class ParamsState:
    """The parameter updates in force, oldest first (the answer to a late joiner)."""

    updates: tuple = ()


def _counts(x) -> dict[str, int]:
    if not isinstance(x, dict) or not all(isinstance(k, str) for k in x):
        raise TypeError("expected a map of counts")
    return {k: _counter(v) for k, v in x.items()}


@message(
    "status",
    id=_str,
    instance=_str,
    task=_str,
    group=_int,
    version=_counter,
    digest=_str,
    episode=_optional(_str),
    estopped=_bool,
    interventions=_counts,
    controller=_dict,
    limits=_dict,
)
class Status:
    """What a robot runs now (the answer to ``robot/<id>/state``). interventions: how often its
    safety envelope changed a command, by reason. controller: the params table in force (whole);
    limits: what it accepts (max_abs_P, max_speed_mps), so a tool can check an update first."""

    id: str
    instance: str
    task: str
    group: int
    version: int
    digest: str
    episode: str | None
    estopped: bool
    interventions: dict = field(default_factory=dict)
    controller: dict = field(default_factory=dict)
    limits: dict = field(default_factory=dict)


@message(
    "world_status",
    task=_str,
    tick=_counter,
    rate_hz=_float,
    elapsed_s=_float,
    overruns=_counter,
    estop=_bool,
    robots=_dict,
)
class WorldStatus:
    """The real-time world's health (the answer to ``world/state``). robots: id -> {"alive",
    "command_age_s" (-1: none yet), "held" (its command is older than the world's command timeout:
    held at zero now), "speed_mps", "late", "stale", "rejected", "lost", and for a task with goals
    "at_goal" (within its tolerance now)}."""

    task: str
    tick: int
    rate_hz: float
    elapsed_s: float
    overruns: int
    estop: bool
    robots: dict


@message("estop", engaged=_bool, reason=_str)
class Estop:
    """Emergency stop: every robot commands zero velocity while engaged. Latching: a robot stays
    stopped until an explicit release, and one that starts while it is engaged starts stopped
    (it asks the world's ledger, ``estop/state``)."""

    engaged: bool
    reason: str


def checked(cls: type[_M], key: str = "?", **values) -> _M:
    """A message built from values received inside another one (a Snapshot's row as a Pose), each
    through its field's converter: WireError naming the key and field, as ``decode`` would."""
    return BUILDERS[cls](values, key)


def encode(msg) -> bytes:
    """Encode a registered message (msgpack packs the fields; ``_default`` what it cannot)."""
    try:
        pack = _local.pack
    except AttributeError:  # one packer per thread (a Packer is not thread-safe)
        pack = _local.pack = msgpack.Packer(default=_default, use_bin_type=True, buf_size=4096).pack
    return pack({"schema": SCHEMA, "type": msg.TYPE, **msg.__dict__})


def decode(payload: bytes, key: str = "?", expect: type | tuple[type, ...] | None = None) -> Any:
    """Decode a payload; WireError naming the key and the field on any problem."""
    try:
        body = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated types
        raise WireError(f"{key}: not a msgpack message ({type(e).__name__})") from None
    if not isinstance(body, dict):
        raise WireError(f"{key}: expected a map, got {type(body).__name__}")
    if body.get("schema") != SCHEMA:
        raise WireError(
            f"{key}: schema {body.get('schema')!r}; this build accepts schema {SCHEMA} only "
            f"(every participant of a swarm must run the same lcv-swarm)"
        )
    cls = MESSAGES.get(str(body.get("type")))
    if cls is None:
        raise WireError(f"{key}: unknown message type {body.get('type')!r}")
    if expect is not None and not issubclass(cls, expect):
        names = [getattr(c, "TYPE", c.__name__) for c in (expect if isinstance(expect, tuple) else (expect,))]
        raise WireError(f"{key}: expected {'/'.join(names)}, got {cls.TYPE}")
    return BUILDERS[cls](body, key)
