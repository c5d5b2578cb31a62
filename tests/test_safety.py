"""The safety envelope and the application's checks, on the memory bus and a manual clock (the
rogue-peer suite through real processes is in test_trust.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lcv import tasks, wire
from lcv.agent.node import Agent, AgentOptions
from lcv.agent.safety import Envelope, SafetyState
from lcv.errors import WireError
from lcv.keys import Keys
from lcv.transport import ManualClock
from lcv.transport.memory import MemoryBus, MemoryNetwork
from lcv.world.batch import run as batch_run
from lcv.world.batch import spawns
from lcv.world.ledger import MAX_UPDATES, ParamsLedger
from lcv.world.realtime import RealtimeWorld
from lcv.world.tick import WorldState, geofence
from tests.test_agent_logic import SWARM, TASK, K, commands, pose, pump, realtime_agent

LAB = tasks.get("antipodal-lab")


def test_a_command_of_50_mps_leaves_at_the_top_speed():
    s = SafetyState(Envelope(top_speed_mps=5.0, dt_s=0.1))
    v = s.apply(np.array([30.0, 40.0]), (0.0, 0.0))
    assert math.hypot(*v) == pytest.approx(5.0) and v[0] / v[1] == pytest.approx(0.75)
    assert s.interventions == {"speed limited to the top speed 5 m/s": 1}


def test_a_robot_steered_out_of_the_geofence_stops_at_its_edge():
    e = Envelope(top_speed_mps=0.1, dt_s=0.1, geofence_m=1.2)
    s = SafetyState(e)
    pos = np.array([1.0, -1.1])
    for _ in range(100):  # a law that drives straight out, diagonally, for 10 s
        v = s.apply(np.array([0.1, -0.1]), pos)
        pos = pos + np.asarray(v) * e.dt_s
        assert abs(pos[0]) <= 1.2 + 1e-12 and abs(pos[1]) <= 1.2 + 1e-12
    assert pos[0] == pytest.approx(1.2) and pos[1] == pytest.approx(-1.2)
    assert s.apply(np.array([0.1, 0.0]), pos) == (0.0, 0.0)  # at the edge: no further out
    assert s.apply(np.array([-0.1, 0.0]), pos) == (-0.1, 0.0)  # back in is allowed
    outside = s.apply(np.array([0.06, 0.05]), np.array([1.5, 0.0]))
    assert outside[0] == 0.0 and outside[1] == pytest.approx(0.05)


def test_the_batch_engines_geofence_is_the_robots_bit_for_bit():
    """world.tick.geofence (the batch engine's, vectorised) against SafetyState._fence (the robot's)
    over random commands and positions: inside, at and beyond the edge, zero and tiny components."""
    rng = np.random.default_rng(7)
    for half, dt in ((1.2, 0.1), (12.5, 0.1), (0.3, 0.05)):
        envelope = Envelope(top_speed_mps=1e6, dt_s=dt, geofence_m=half)
        pos = rng.uniform(-1.3 * half, 1.3 * half, (400, 2))
        pos[:40] = half * rng.choice([-1.0, 1.0], (40, 2))  # on the edge
        v = rng.normal(0.0, 2.0 * half / dt / 10, (400, 2))
        v[40:80, 0] = 0.0
        v[80:120] *= 1e-13
        out, held = geofence(v, pos, half, dt)
        for k in range(len(v)):
            robot = SafetyState(envelope)
            want = robot._fence((float(v[k, 0]), float(v[k, 1])), (float(pos[k, 0]), float(pos[k, 1])))
            assert (out[k, 0], out[k, 1]) == want, (v[k], pos[k])
            assert bool(held[k]) == bool(robot.interventions), (v[k], pos[k])
        assert held.any() and not held.all()  # the cases cover both


def test_the_batch_engine_holds_robots_in_the_geofence_and_only_with_one():
    fenced = tasks.make("cohesion", {"geofence": True, "arena_m": 12.5})
    free = tasks.make("cohesion", {"arena_m": 12.5})
    r = batch_run(fenced, fenced.preset, *spawns(fenced, [2]), order="sequential", steps=40, record=True)
    r0 = batch_run(free, free.preset, *spawns(free, [2]), order="sequential", steps=40, record=True)
    assert r.state.fenced.sum() > 0 and np.abs(r.pos).max() <= 12.5 + 1e-12
    assert r0.state.fenced.sum() == 0 and np.abs(r0.pos).max() > 12.5  # the same flock leaves a free arena
    start = r.pos[-1, 0]  # where the run ended, some robots held at the edge: drive everyone outwards
    toward_the_edge = np.sign(start)[None] * 50.0
    lockstep = WorldState.single(fenced, start, r.vel[0, 0])
    lockstep.move(np.arange(fenced.n_robots), toward_the_edge)
    batch = WorldState.single(fenced, start, r.vel[0, 0])
    batch.robots_fence = True
    batch.move(np.arange(fenced.n_robots), toward_the_edge)
    assert batch.fenced.sum() > 0  # the move crosses the fence...
    assert lockstep.fenced.sum() == 0  # ...which a world with robot processes leaves to them


def test_the_acceleration_limit_ramps_up_and_brakes_before_the_fence():
    e = Envelope(top_speed_mps=1.0, dt_s=0.1, max_accel_mps2=2.0, geofence_m=1.0)
    s = SafetyState(e)
    v = s.apply(np.array([1.0, 0.0]), (0.0, 0.0))
    assert v[0] == pytest.approx(0.2)  # 2 m/s^2 x 0.1 s
    pos, speeds = np.zeros(2), []
    for _ in range(60):
        v = s.apply(np.array([1.0, 0.0]), pos)
        pos = pos + np.asarray(v) * e.dt_s
        speeds.append(v[0])
    assert pos[0] <= 1.0 + 1e-9 and max(speeds) <= 1.0 + 1e-12
    assert all(abs(b - a) <= 0.2 + 1e-9 for a, b in zip(speeds, speeds[1:]))
    s.stop()
    assert s.apply(np.array([1.0, 0.0]), (0.0, 0.0))[0] == pytest.approx(0.2)  # from rest again


def test_an_update_may_lower_the_top_speed_never_raise_it():
    net = MemoryNetwork()
    clock = ManualClock()
    agent, world = realtime_agent(net, clock)
    faster = {"max_speed_mps": 50.0, "P": (TASK.preset.P_array * -10).tolist()}
    world.put(K.params, wire.encode(wire.ParamsUpdate(version=1, controller=faster)))
    pump(agent)
    acks = [wire.decode(p, k, wire.Ack) for k, p in net.puts if k == K.ack("r0")]
    assert acks[-1].state == "rejected" and "exceeds this robot's limit 5" in acks[-1].reason
    slower = {"max_speed_mps": 2.0}
    world.put(K.params, wire.encode(wire.ParamsUpdate(version=2, controller=slower)))
    pose(world, 1.0)
    pump(agent)
    assert math.hypot(*commands(net)[-1].vel) == pytest.approx(2.0)


def test_the_estop_latches_and_a_robot_that_starts_while_engaged_starts_stopped():
    net = MemoryNetwork()
    world = MemoryBus(net)
    ledger = ParamsLedger(world, SWARM, ("r0", "r1", "r2", "r3"))
    try:
        world.put(K.estop, wire.encode(wire.Estop(engaged=True, reason="person in the arena")))
        clock = ManualClock()
        agent = Agent(MemoryBus(net), SWARM, "r0", TASK, TASK.preset, AgentOptions(), clock=clock)
        agent.start()
        assert agent.estopped
        world.put(
            K.episode,
            wire.encode(
                wire.Episode(
                    episode="e1",
                    task=TASK.id,
                    order="realtime",
                    steps=-1,
                    ids=("r0", "r1", "r2", "r3"),
                    controller=None,
                    version=0,
                    realtime=True,
                    rate_hz=10.0,
                    scenario=TASK.scenario.to_json(),
                )
            ),
        )
        for stamp in (1.0, 2.0, 3.0):
            clock.advance(0.1)
            pose(world, stamp)
            pump(agent)
        assert {c.vel for c in commands(net)} == {(0.0, 0.0)}
        world.put(K.estop, wire.encode(wire.Estop(engaged=False, reason="clear")))
        clock.advance(0.1)
        pose(world, 4.0)
        pump(agent)
        assert commands(net)[-1].vel != (0.0, 0.0)
    finally:
        ledger.close()


def test_forged_poses_are_dropped_by_the_agent():
    net = MemoryNetwork()
    clock = ManualClock()
    agent, world = realtime_agent(net, clock)
    pose(world, 1.0)
    pump(agent)
    # r1's cell key, but the body says r2; and a pose for r0 published on r1's world key
    world.put(
        K.robot_pose("r1", (0, 0)), wire.encode(wire.Pose(id="r2", stamp=1.0, pos=(-9.5, 0.0), vel=(0.0, 0.0), group=0))
    )
    world.put(K.world_pose("r1"), wire.encode(wire.Pose(id="r0", stamp=2.0, pos=(50.0, 50.0), vel=(0.0, 0.0), group=0)))
    clock.advance(0.05)
    pump(agent)
    agent._pull_neighbours(clock.monotonic())
    assert "r2" not in agent.table.fresh(clock.monotonic())
    assert agent.own_pose is not None and agent.own_pose[0].pos == (-10.0, 0.0)


def test_the_world_drops_forged_and_too_fast_commands():
    net = MemoryNetwork()
    bus = MemoryBus(net)
    ids = ("r0", "r1", "r2", "r3")
    world = RealtimeWorld(bus, SWARM, TASK, ids, WorldState(TASK, *[a for a in _spawn()]), rate_hz=10.0)
    rogue = MemoryBus(net)

    def cmd(rid, vel):
        return wire.encode(
            wire.Command(id=rid, episode=world.episode, tick=1, vel=vel, version=0, stamp=0.0, realtime=True)
        )

    rogue.put(K.cmd_vel("r1"), cmd("r0", (1.0, 0.0)))  # speaks for r0 on r1's key
    rogue.put(K.cmd_vel("r2"), cmd("r2", (400.0, 0.0)))  # 400 m/s
    rogue.put(K.cmd_vel("r3"), cmd("r3", (3.0, 4.0)))  # within the top speed: taken
    assert set(world._latest) == {"r3"}
    assert world.rejected == {K.cmd_vel("r1"): 1, K.cmd_vel("r2"): 1}


def _spawn():
    from lcv.world.batch import spawns

    return spawns(TASK, [0])


@pytest.mark.parametrize("field, value", [("version", 2**63), ("version", 2**64 - 1), ("version", -1)])
def test_versions_beyond_63_bits_or_negative_do_not_decode(field, value):
    body = wire.msgpack.packb({"schema": wire.SCHEMA, "type": "params", "version": value, "controller": {"P": [[0.0]]}})
    with pytest.raises(WireError, match="non-negative 63-bit"):
        wire.decode(body, "k", wire.ParamsUpdate)


def test_poses_far_away_or_stamped_1e308_do_not_decode():
    for stamp, pos in ((1e308, (0.0, 0.0)), (1.0, (1e9, 0.0))):
        body = wire.msgpack.packb(
            {
                "schema": wire.SCHEMA,
                "type": "pose",
                "id": "r0",
                "stamp": stamp,
                "pos": list(pos),
                "vel": [0.0, 0.0],
                "group": 0,
            }
        )
        with pytest.raises(WireError):
            wire.decode(body, "k", wire.Pose)


def test_the_ledger_is_bounded_and_ignores_robots_outside_the_swarm():
    net = MemoryNetwork()
    world = MemoryBus(net)
    ledger = ParamsLedger(world, SWARM, ("r0", "r1"))
    try:
        op, r0 = MemoryBus(net), MemoryBus(net)

        def accepted(v: int) -> None:  # r0's answer: an update supersedes others once a robot runs it
            ack = wire.Ack(id="r0", version=v, state="applied", reason=None, running=v, digest="d")
            r0.put(K.ack("r0"), wire.encode(ack))

        for v in range(1, 1001):  # a tune's worth of P-only updates to everyone
            op.put(K.params, wire.encode(wire.ParamsUpdate(version=v, controller={"P": [[float(v)]]})))
            accepted(v)
        assert [u.version for u in ledger.updates] == [1000]
        op.put(K.params, wire.encode(wire.ParamsUpdate(version=1001, controller={"P": [[0.0]]}, robots=("r9",))))
        assert [u.version for u in ledger.updates] == [1000]
        structure = {"scalars": [], "vectors": [], "P": []}
        op.put(K.params, wire.encode(wire.ParamsUpdate(version=1002, controller=structure, robots=("r0",))))
        accepted(1002)
        op.put(K.params, wire.encode(wire.ParamsUpdate(version=1003, controller={"P": [[1.0]]}, robots=("r0",))))
        accepted(1003)
        assert [u.version for u in ledger.updates] == [1000, 1002, 1003]  # P alone keeps the structure
        # one that is not answered yet supersedes nothing: what is in force stays until a robot runs it
        op.put(K.params, wire.encode(wire.ParamsUpdate(version=1004, controller={"P": [[2.0]]})))
        assert [u.version for u in ledger.updates] == [1000, 1002, 1003, 1004]
        accepted(1004)
        assert [u.version for u in ledger.updates] == [1002, 1004]
        for v in range(2000, 2000 + 2 * MAX_UPDATES):  # updates that supersede nothing
            op.put(K.params, wire.encode(wire.ParamsUpdate(version=v, controller={"P": [[1.0]]}, group=v)))
        assert len(ledger.updates) == MAX_UPDATES
    finally:
        ledger.close()


def robot_of(keys: Keys, key: str) -> str | None:
    """The robot id a robot/<id>/... or world/<id>/... key of a swarm names, by splitting it (the
    reference Keys.speaks_for must agree with)."""
    parts = key.split("/")
    if len(parts) >= 5 and parts[:2] == keys.prefix.split("/") and parts[2] in ("robot", "world"):
        return parts[3]
    return None


def test_keys_name_the_robot_they_speak_for():
    k = Keys("s")
    assert k.speaks_for(k.cmd_vel("r1"), "r1") and k.speaks_for(k.robot_pose("r2", (1, -3)), "r2")
    assert k.speaks_for(k.world_pose("r3"), "r3") and not k.speaks_for(k.params, "params")
    assert not Keys("t").speaks_for(k.cmd_vel("r1"), "r1")
    keys = [
        k.cmd_vel("r1"),
        k.robot_pose("r1", (0, 0)),
        k.world_pose("r1"),
        k.params,
        k.tick,
        "lcv/s/robot/r1",
        "lcv/s/robot/r1/",
        "lcv/s/robot//pose",
        "lcv/s/world/r1/pose",
        "lcv/t/robot/r1/cmd_vel",
        "lcv/s/robotx/r1/a",
        "lcv/ss/robot/r1/a",
        "x/s/robot/r1/a",
        "lcv/s/robot/r10/cmd_vel",
    ]
    for key in keys:  # the fast check answers as the parse does, for ids that would fool a prefix test
        assert k.speaker(key) == robot_of(k, key), key
        assert not k.speaks_for(key, None)  # type: ignore[arg-type]  # a key naming no robot speaks for no one
        for rid in ("r1", "r10", "r", "", "r1/pose", "r1/cmd_vel", "pose", "s", "robot"):
            assert k.speaks_for(key, rid) == (robot_of(k, key) == rid), (key, rid)
