"""Property-based: well-formed-but-wrong messages of every type on every key a robot, the
real-time world and the ledger listen to, through the real decoders and handlers (memory bus).
No handler may raise; the robot still drives afterwards."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lcv import tasks, wire
from lcv.agent.node import Agent, AgentOptions
from lcv.keys import Keys
from lcv.transport import ManualClock
from lcv.transport.memory import MemoryBus, MemoryNetwork
from lcv.world.batch import spawns
from lcv.world.ledger import ParamsLedger
from lcv.world.realtime import RealtimeWorld
from lcv.world.tick import WorldState
from tests.test_agent_logic import pump

TASK = tasks.get("foraging")  # has an environment: counters travel too
IDS = tuple(f"r{i}" for i in range(TASK.n_robots))
K = Keys("fz")

ids = st.sampled_from(list(IDS) + ["r99", "world", "x" * 64])
finite = st.one_of(
    st.sampled_from([0.0, -1.0, 1.0, 5.0, 1e6, -1e6, 1e300, -1e300, 2.0**53]),
    st.floats(allow_nan=False, allow_infinity=False),
)


def array(max_dims: int = 3):
    shape = st.lists(st.integers(0, 6), min_size=0, max_size=max_dims)
    return shape.flatmap(
        lambda s: st.builds(
            lambda vals: {"shape": s, "f8": np.array(vals, dtype="<f8").reshape(s).tobytes()},
            st.lists(finite, min_size=int(np.prod(s)), max_size=int(np.prod(s))),
        )
    )


def P():
    rows = st.lists(st.lists(finite, min_size=0, max_size=6), min_size=0, max_size=6)
    return rows


controller = st.one_of(
    st.fixed_dictionaries({"P": P()}),
    st.fixed_dictionaries({"max_speed_mps": finite, "P": P()}),
    st.fixed_dictionaries({"gain": finite, "speed_rule": st.sampled_from(["clip", "renormalise", "fast"])}),
    st.fixed_dictionaries(
        {
            "scalars": st.lists(
                st.fixed_dictionaries(
                    {
                        "name": st.sampled_from(["a", "b"]),
                        "of": st.sampled_from(["one", "goal_distance", "nn_distance", "zz"]),
                    }
                ),
                max_size=2,
            ),
            "vectors": st.lists(
                st.fixed_dictionaries(
                    {"name": st.sampled_from(["u", "v"]), "of": st.sampled_from(["nn_unit", "closest_point_unit", "q"])}
                ),
                max_size=2,
            ),
            "P": P(),
        }
    ),
    st.dictionaries(st.text(max_size=5), finite, max_size=2),
)

BY_CONVERTER = {
    wire._str: st.one_of(ids, st.sampled_from(["foraging-v0", "foraging", "antipodal", "nope", "", "e1"])),
    wire._int: st.one_of(st.integers(-10, 10), st.just(2**40)),
    wire._float: finite,
    wire._bool: st.booleans(),
    wire._vec2: st.tuples(finite, finite),
    wire._array: array(),
    wire._arrays: st.dictionaries(st.sampled_from(["counters", "x"]), array(2), max_size=2),
    wire._floats: array(),
    wire._floats_map: st.dictionaries(st.sampled_from(["counters", "x"]), array(2), max_size=2),
    wire._sensing: st.sampled_from(wire.SENSING),
    wire._dict: controller,
    wire._counter: st.one_of(st.integers(0, 10), st.sampled_from([2**62, 2**63 - 1])),
    wire._tick: st.one_of(st.integers(-1, 10), st.just(2**63 - 1)),
    wire._stamp: st.one_of(st.sampled_from([-1.0, 0.0, 1.0, 2.0**53]), st.floats(-1.0, 2.0**53)),
    wire._position: st.tuples(st.floats(-1e7, 1e7), st.floats(-1e7, 1e7)),
    wire._values: st.one_of(st.just(TASK.scenario.to_json()), st.dictionaries(st.text(max_size=5), finite, max_size=2)),
    wire._counts: st.dictionaries(st.text(max_size=5), st.integers(0, 2**63 - 1), max_size=2),
    wire._ack_state: st.sampled_from(wire.ACK_STATES),
    wire._yaw: st.floats(-4.0, 4.0),
}


def strategy(conv):
    """Values the converter accepts (so the message decodes), chosen to be wrong for the roster."""
    if conv in BY_CONVERTER:
        return BY_CONVERTER[conv]
    inner = getattr(conv, "inner", None)
    if conv.__name__.startswith("optional_"):
        return st.one_of(st.none(), strategy(inner))
    if conv.__name__.startswith("tuple_of_"):
        return st.lists(strategy(inner), max_size=6)
    if conv is wire._update:
        return st.builds(
            lambda v, c: {"schema": wire.SCHEMA, "type": "params", "version": v, "controller": c},
            BY_CONVERTER[wire._counter],
            controller,
        )
    return st.lists(st.one_of(st.integers(0, 5), controller), max_size=2)  # RunRequest.switches


def body_of(cls):
    """A body of type ``cls`` that decodes, every field a plausible value, mostly wrong."""
    fields = {f.name: strategy(wire.CONVERTERS[cls][f.name]) for f in wire.FIELDS[cls]}
    return st.fixed_dictionaries(fields).map(lambda d: {"schema": wire.SCHEMA, "type": cls.TYPE, **d})


#: Each key a robot, the world or the ledger listens to, with the message type it expects.
KEYS = {
    K.episode: wire.Episode,
    K.tick: wire.Tick,
    K.robot_tick("r0"): wire.Tick,
    K.params: wire.ParamsUpdate,
    K.robot_params("r0"): wire.ParamsUpdate,
    K.robot_params("r99"): wire.ParamsUpdate,
    K.estop: wire.Estop,
    K.world_pose("r0"): wire.Pose,
    K.env: wire.Env,
    K.robot_pose("r1", (0, 0)): wire.Pose,
    K.robot_pose("r0", (0, 0)): wire.Pose,
    K.cmd_vel("r1"): wire.Command,
    K.ready("r1"): wire.Ready,
    K.world_snapshot: wire.Snapshot,
}
ANY_TYPE = sorted(wire.MESSAGES.values(), key=lambda c: c.TYPE)


def keyed_message():
    """(key, body): mostly the type the key carries, sometimes any other."""

    def for_key(key):
        cls = st.one_of(st.just(KEYS[key]), st.just(KEYS[key]), st.just(KEYS[key]), st.sampled_from(ANY_TYPE))
        return cls.flatmap(body_of).map(lambda b: (key, b))

    return st.sampled_from(sorted(KEYS)).flatmap(for_key)


def swarm():
    net = MemoryNetwork()
    clock = ManualClock()
    world_bus = MemoryBus(net)
    world = RealtimeWorld(world_bus, "fz", TASK, IDS, WorldState(TASK, *spawns(TASK, [0])), rate_hz=20.0)
    ledger = ParamsLedger(world_bus, "fz", IDS)
    agent = Agent(MemoryBus(net), "fz", "r0", TASK, TASK.preset, AgentOptions(), clock=clock)
    agent.start()
    world.announce()
    pump(agent)
    return net, clock, world, ledger, agent, MemoryBus(net)


@pytest.mark.slow
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(keyed_message(), min_size=1, max_size=12))
def test_no_handler_raises_and_the_robot_still_drives(msgs):
    net, clock, world, ledger, agent, rogue = swarm()
    try:
        for key, body in msgs:
            try:
                payload = wire.msgpack.packb(body, use_bin_type=True)
            except (OverflowError, TypeError, ValueError):
                continue  # not even msgpack can say it
            rogue.put(key, payload)
            clock.advance(0.01)
            pump(agent)
        faults = {**agent.bus.faults.errors, **world.bus.faults.errors}
        assert not faults, faults
        # still alive and driving: a fresh, valid episode and pose give a command
        world.episode = "fresh"
        world.announce()
        pump(agent)
        rogue.put(K.estop, wire.encode(wire.Estop(engaged=False, reason="fuzz over")))
        rogue.put(K.world_pose("r0"), wire.encode(wire.Pose(id="r0", stamp=1.0, pos=(1.0, 1.0), vel=(0.0, 0.0))))
        clock.advance(0.01)
        pump(agent)
        sent = [wire.decode(p, k) for k, p in net.puts if k == K.cmd_vel("r0")]
        assert sent and np.isfinite(sent[-1].vel).all()
    finally:
        ledger.close()
