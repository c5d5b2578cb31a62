"""The wire codec: every message round-trips, the compiled field builders decide exactly as a plain
loop over the fields would, and the bytes keep their documented form."""

from __future__ import annotations

from dataclasses import MISSING

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lcv import files, wire
from lcv.errors import WireError

from .test_fuzz_handlers import ANY_TYPE, body_of


def reference_build(cls, body: dict, key: str):
    """What a message's builder must do, written as the plain loop over its fields."""
    values = {}
    for f in wire.FIELDS[cls]:
        if f.name not in body:
            if f.default is MISSING and f.default_factory is MISSING:
                raise WireError(f"{key}: {cls.TYPE} is missing field '{f.name}'")
            continue
        try:
            values[f.name] = wire.CONVERTERS[cls][f.name](body[f.name])
        except (TypeError, ValueError) as e:
            raise WireError(f"{key}: {cls.TYPE} field '{f.name}': {e}") from None
    return cls(**values)


def plain(msg) -> dict:
    """A message's fields as plain data (Floats and arrays as lists), to compare two messages."""
    return {f.name: files.to_builtin(getattr(msg, f.name)) for f in wire.FIELDS[type(msg)]}


def outcome(build, body):
    try:
        return "ok", plain(build(body))
    except WireError as e:
        return "error", str(e)


#: values no converter accepts for any field (wrong type, not finite, out of range)
BAD = st.sampled_from([None, "x", 1.5, float("nan"), -2, 2**63, [1, 2, 3], {"shape": [1]}, b"\x00", True])


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(ANY_TYPE).flatmap(lambda cls: st.tuples(st.just(cls), body_of(cls))), st.data())
def test_every_message_decodes_as_the_plain_field_loop_does_and_round_trips(case, data):
    cls, body = case
    key = "lcv/s/some/key"
    msg = wire.decode(msgpack.packb(body, use_bin_type=True), key)
    assert type(msg) is cls
    assert plain(msg) == plain(reference_build(cls, body, key))
    assert plain(wire.checked(cls, key, **{k: v for k, v in body.items() if k not in ("schema", "type")})) == plain(msg)
    again = wire.decode(wire.encode(msg), key, cls)  # what a peer makes of what we send
    assert plain(again) == plain(msg)
    # a field dropped or spoilt: the same message, or the same error naming key and field
    name = data.draw(st.sampled_from([f.name for f in wire.FIELDS[cls]]))
    dropped = {k: v for k, v in body.items() if k != name}
    assert outcome(lambda b: wire.BUILDERS[cls](b, key), dropped) == outcome(
        lambda b: reference_build(cls, b, key), dropped
    )
    spoilt = {**body, name: data.draw(BAD)}
    assert outcome(lambda b: wire.BUILDERS[cls](b, key), spoilt) == outcome(
        lambda b: reference_build(cls, b, key), spoilt
    )
    other = data.draw(st.sampled_from([f.name for f in wire.FIELDS[cls]]))  # spoilt and another dropped:
    both = {k: v for k, v in spoilt.items() if k != other}  # the first field in order decides
    assert outcome(lambda b: wire.BUILDERS[cls](b, key), both) == outcome(lambda b: reference_build(cls, b, key), both)


def test_a_missing_or_bad_field_is_named_with_its_key():
    body = {
        "schema": wire.SCHEMA,
        "type": "command",
        "id": "r1",
        "episode": "e",
        "tick": 3,
        "vel": [0.0, 1.0],
        "version": 1,
    }
    with pytest.raises(WireError, match=r"^k/cmd: command is missing field 'stamp'$"):
        wire.decode(msgpack.packb(body), "k/cmd")
    with pytest.raises(WireError, match=r"^k/cmd: command field 'vel': nan is not finite$"):
        wire.decode(msgpack.packb({**body, "stamp": 1.0, "vel": [float("nan"), 0.0]}), "k/cmd")
    cmd = wire.decode(msgpack.packb({**body, "stamp": 1.0}), "k/cmd")
    assert cmd.realtime is False  # a field with a default may be absent


def test_absent_fields_take_their_defaults_and_each_message_its_own_dict():
    body = {
        "schema": wire.SCHEMA,
        "type": "episode",
        "episode": "e",
        "task": "antipodal",
        "order": "synchronous",
        "steps": 1,
        "ids": ["r0"],
        "controller": None,
        "version": 1,
        "realtime": False,
        "rate_hz": 10.0,
    }
    a, b = (wire.decode(msgpack.packb(body)) for _ in range(2))
    assert a.sensing == "robots" and a.scenario == {} and a.scenario is not b.scenario


def test_the_bytes_keep_their_form_numpy_values_included():
    """A payload is the map {schema, type, fields in declared order}; numpy scalars travel as plain
    numbers and arrays as {shape, f8}; nested messages as their own maps."""
    cmd = wire.Command(
        id="r1",
        episode="e",
        tick=np.int64(7),
        vel=(np.float64(0.5), 1.0),
        version=2,
        stamp=3.0,
        realtime=np.bool_(True),
    )
    raw = msgpack.packb(
        {
            "schema": wire.SCHEMA,
            "type": "command",
            "id": "r1",
            "episode": "e",
            "tick": 7,
            "vel": [0.5, 1.0],
            "version": 2,
            "stamp": 3.0,
            "realtime": True,
        },
        use_bin_type=True,
    )
    assert wire.encode(cmd) == raw
    pos = np.arange(4.0).reshape(2, 2)
    tick = wire.decode(
        wire.encode(
            wire.Tick(
                episode="e", tick=1, robots=None, pos=np.asfortranarray(pos), vel=pos, env={"counters": np.zeros(3)}
            )
        )
    )
    assert np.asarray(tick.pos).tolist() == pos.tolist() and tick.env["counters"].shape == (3,)
    assert msgpack.unpackb(wire.encode(tick))["pos"] == {"shape": [2, 2], "f8": pos.astype("<f8").tobytes()}
    state = wire.ParamsState(updates=(wire.ParamsUpdate(version=1, controller={"P": [[1.0]]}),))
    assert wire.decode(wire.encode(state)) == state
    with pytest.raises(TypeError, match="cannot encode a set"):
        wire.encode(wire.Estop(engaged=True, reason={"not", "a", "string"}))  # type: ignore[arg-type]


def test_a_message_with_a_post_init_is_refused_at_registration():
    with pytest.raises(TypeError, match="no __post_init__"):

        @wire.message("bad_message", x=wire._int)
        class Bad:
            x: int

            def __post_init__(self):
                pass


FAST = sorted(
    {c for cls in wire.MESSAGES.values() for c in wire.CONVERTERS[cls].values() if hasattr(c, "fast")},
    key=lambda c: c.__name__,
)
NUMBERS = [
    0.0,
    -0.0,
    1.5,
    -1.0,
    -1.0000001,
    4.0,
    4.0000001,
    -4.0,
    1e7,
    1e7 + 2,
    -1e7,
    2.0**53,
    2.0**53 * 2,
    float("inf"),
    float("-inf"),
    float("nan"),
    0,
    1,
    -1,
    -2,
    2**63 - 1,
    2**63,
    True,
    False,
]


def _arr(shape, values, **extra) -> dict:
    return {"shape": shape, "f8": np.asarray(values, dtype="<f8").tobytes(), **extra}


ARRAYS = [
    _arr([2, 2], [0.5, -1.0, 2.0, 3.0]),
    _arr([0, 2], []),
    _arr([3, 2], np.arange(6.0)),
    _arr([2], [1.0, 2.0]),
    _arr([2, 2], [1.0, float("nan"), 0.0, 0.0]),
    _arr([1, 2], [float("inf"), 0.0]),
    _arr([1, 2], [1e308, 1e308]),  # finite, but the sum overflows: the converter decides
    _arr([2, 2], [1.0, 2.0]),
    _arr([True, 2], [1.0, 2.0]),
    _arr([-1, -2], [1.0, 2.0]),
    _arr([1.0, 2], [0.0, 0.0]),
    _arr([1, 2], [0.0, 0.0], extra=1),
    {"shape": [1, 2], "f8": [0.0, 0.0]},
    {"shape": (1, 2), "f8": bytes(16)},
    {"f8": bytes(16), "shape": [1, 2]},
    {"shape": [1, 2]},
]
VALUES = [
    *NUMBERS,
    "r1",
    "",
    None,
    b"x",
    [1.0, 2.0],
    (1.0, 2.0),
    [1.0],
    [1.0, 2.0, 3.0],
    [1, 2.0],
    *([a, b] for a in NUMBERS[:16] for b in (0.5, float("nan"), 1e7 + 2)),
    *ARRAYS,
]


@pytest.mark.parametrize("conv", FAST, ids=lambda c: c.__name__)
def test_a_fast_path_accepts_only_what_its_converter_accepts_and_gives_the_same_value(conv):
    check, value = conv.fast
    env = wire.fast_path_names()
    taken = 0
    for x in VALUES:
        scope = {"x": x}
        if eval(check, env, scope):  # noqa: S307 - the converter's own fast-path expression
            fast = eval(value, env, scope)  # noqa: S307
            assert fast == conv(x) and type(fast) is type(conv(x)), (conv.__name__, x)
            taken += 1
    assert taken >= 2  # the fast path is taken for ordinary values
