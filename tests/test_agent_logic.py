"""The agent's and the lockstep world's logic on an in-process bus and a manual clock: e-stop,
stale pose, late joiner, scheduled swap, silent robot, in milliseconds. (The real-process tests
prove the same behaviours through Zenoh; these pin the logic down.)"""

from __future__ import annotations

import queue

import numpy as np
import pytest

from lcv import tasks, wire
from lcv.agent.node import Agent, AgentOptions
from lcv.keys import Keys
from lcv.transport import ManualClock
from lcv.transport.memory import MemoryBus, MemoryNetwork
from lcv.world.ledger import ParamsLedger
from lcv.world.lockstep import LockstepWorld

TASK = tasks.get("antipodal")
SWARM = "t"
K = Keys(SWARM)


@pytest.fixture
def net():
    return MemoryNetwork()


def pump(agent: Agent) -> None:
    """Everything waiting in the agent's inbox, then one timed-out pass (watchdog, timer)."""
    while True:
        try:
            item = agent.inbox.get_nowait()
        except queue.Empty:
            break
        agent.step(item)
    agent.step(None)


def commands(net: MemoryNetwork, rid: str = "r0") -> list[wire.Command]:
    return [wire.decode(p, k, wire.Command) for k, p in net.puts if k == K.cmd_vel(rid)]


def realtime_agent(net, clock, stale_s=0.5) -> tuple[Agent, MemoryBus]:
    world = MemoryBus(net)
    agent = Agent(MemoryBus(net), SWARM, "r0", TASK, TASK.preset, AgentOptions(stale_s=stale_s), clock=clock)
    agent.start()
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
    pump(agent)
    return agent, world


def pose(world: MemoryBus, stamp: float, pos=(-10.0, 0.0)) -> None:
    world.put(K.world_pose("r0"), wire.encode(wire.Pose(id="r0", stamp=stamp, pos=pos, vel=(0.0, 0.0), group=0)))


def test_a_fresh_pose_moves_the_robot_and_a_stale_one_stops_it(net):
    clock = ManualClock()
    agent, world = realtime_agent(net, clock, stale_s=0.5)
    pose(world, 1.0)
    pump(agent)
    moving = commands(net)[-1]
    assert np.hypot(*moving.vel) == pytest.approx(5.0) and moving.tick == 1
    clock.advance(0.6)  # no pose for longer than stale_s: the watchdog sends zero
    pump(agent)
    assert commands(net)[-1].vel == (0.0, 0.0)


STARTS = np.array([[-10.0, 0.0], [10.0, 0.0], [0.0, 10.0], [0.0, -10.0]])


def snapshot(world: MemoryBus, tick: int, fresh=(True, True, True, True), pos=STARTS) -> None:
    n = len(pos)
    world.put(
        K.world_snapshot,
        wire.encode(wire.Snapshot(tick=tick, pos=pos, vel=np.zeros((n, 2)), yaw=np.zeros(n), fresh=tuple(fresh))),
    )


def test_with_the_world_sensing_a_robot_drives_from_its_row_of_the_snapshot(net):
    """Its own pose is its row, the other rows what it senses: the command is the batch engine's
    row bit for bit; a snapshot of the wrong shape is dropped; a row that is not fresh makes its
    own pose stale (zero); it publishes no pose of its own."""
    from lcv.world.tick import WorldState

    clock = ManualClock()
    world = MemoryBus(net)
    agent = Agent(MemoryBus(net), SWARM, "r0", TASK, TASK.preset, AgentOptions(stale_s=0.5), clock=clock)
    agent.start()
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
                sensing="world",
            )
        ),
    )
    pump(agent)
    pos = STARTS + [[0.5, 0.3], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]
    snapshot(world, 1, pos=pos)
    pump(agent)
    got = commands(net)[-1]
    view = WorldState.single(TASK, pos, np.zeros((4, 2))).view(np.arange(4))
    want = TASK.command(TASK.preset, view)[0, 0]
    assert got.tick == 1 and got.vel == (float(want[0]), float(want[1])) and np.hypot(*got.vel) > 1.0
    snapshot(world, 2, pos=STARTS[:3])  # three rows for four robots: dropped
    pump(agent)
    assert agent.snapshot is not None and agent.snapshot[0].tick == 1
    snapshot(world, 3, fresh=(False, True, True, True))  # no pose for r0 (motion capture lost it)
    clock.advance(0.6)
    pump(agent)
    assert commands(net)[-1].vel == (0.0, 0.0)
    assert not [k for k, _ in net.puts if k.startswith(f"{K.prefix}/robot/r0/pose")]


def test_estop_zeroes_the_next_command(net):
    clock = ManualClock()
    agent, world = realtime_agent(net, clock)
    pose(world, 1.0)
    pump(agent)
    assert commands(net)[-1].vel != (0.0, 0.0)
    world.put(K.estop, wire.encode(wire.Estop(engaged=True, reason="test")))
    pump(agent)
    assert commands(net)[-1].vel == (0.0, 0.0) and agent.estopped
    clock.advance(0.1)
    pose(world, 2.0)
    pump(agent)
    assert commands(net)[-1].vel == (0.0, 0.0)


def test_an_update_scheduled_for_tick_k_applies_on_the_pose_of_tick_k(net):
    clock = ManualClock()
    agent, world = realtime_agent(net, clock)
    new = {"P": (TASK.preset.P_array * 0.5).tolist()}
    world.put(K.params, wire.encode(wire.ParamsUpdate(version=7, controller=new, at_tick=5)))
    for stamp in (3.0, 4.0, 5.0, 6.0):
        clock.advance(0.1)
        pose(world, stamp)
        pump(agent)
    by_tick = {c.tick: c.version for c in commands(net) if c.tick >= 3}
    assert by_tick == {3: 0, 4: 0, 5: 7, 6: 7}
    acks = [wire.decode(p, k, wire.Ack) for k, p in net.puts if k == K.ack("r0")]
    assert [(a.state, a.tick) for a in acks] == [("scheduled", 5), ("applied", 5)]


def test_a_late_joiner_asks_the_ledger_and_runs_the_current_parameters(net):
    world = MemoryBus(net)
    ledger = ParamsLedger(world, SWARM)
    try:
        doubled = {"P": (TASK.preset.P_array * 2).tolist()}
        world.put(K.params, wire.encode(wire.ParamsUpdate(version=3, controller=doubled)))
        agent = Agent(MemoryBus(net), SWARM, "r0", TASK, TASK.preset, clock=ManualClock())
        agent.start()
        assert agent.params.version == 3
        np.testing.assert_array_equal(agent.params.controller.P, TASK.preset.P_array * 2)
    finally:
        ledger.close()


def test_a_silent_robot_fails_the_lockstep_episode_with_its_id(net):
    world_bus = MemoryBus(net)
    world = LockstepWorld(world_bus, SWARM, TASK, ("r0", "r1", "r2", "r3"), tick_timeout_s=0.05, ready_timeout_s=0.05)
    for rid in ("r0", "r1", "r2", "r3"):  # alive, but nobody answers
        MemoryBus(net).token(K.alive("robot", rid, "i0"))
    reply = world.run(
        wire.RunRequest(task=TASK.id, order="sequential", seed=0, steps=5, controller=None, timeout_s=5.0)
    )
    assert not reply.ok and reply.robot == "r0" and "did not answer" in (reply.error or "")


def test_a_robot_refuses_an_episode_of_another_scenario(net):
    clock = ManualClock()
    world = MemoryBus(net)
    agent = Agent(MemoryBus(net), SWARM, "r0", TASK, TASK.preset, clock=clock)
    agent.start()
    other = tasks.make("antipodal", {"start_radius_m": 5.0})
    world.put(
        K.episode,
        wire.encode(
            wire.Episode(
                episode="e2",
                task=TASK.id,
                order="sequential",
                steps=10,
                ids=("r0", "r1", "r2", "r3"),
                controller=None,
                version=1,
                realtime=False,
                rate_hz=10.0,
                scenario=other.scenario.to_json(),
            )
        ),
    )
    pump(agent)
    ready = [wire.decode(p, k, wire.Ready) for k, p in net.puts if k == K.ready("r0")]
    assert ready and ready[-1].error and "start_radius_m" in ready[-1].error
    assert agent.episode is None


def test_the_real_time_world_counts_a_robot_waiting_until_it_answers_a_pose_then_stale_or_late(net):
    """Before a robot's first command for a pose (nothing yet, or the zeros it sends while it has no
    pose: tick -1) it is starting, not stale, however old that zero is; afterwards a command older
    than the timeout is stale and one for an older pose than the previous tick is late."""
    import time

    from lcv.world.batch import spawns
    from lcv.world.realtime import RealtimeRecord, RealtimeWorld
    from lcv.world.tick import WorldState

    ids = ("r0", "r1", "r2", "r3")
    world = RealtimeWorld(MemoryBus(net), SWARM, TASK, ids, WorldState(TASK, *spawns(TASK, [0])), rate_hz=10.0)
    robot = MemoryBus(net)

    def command(rid, tick, vel=(0.1, 0.0)):
        robot.put(
            K.cmd_vel(rid),
            wire.encode(
                wire.Command(id=rid, episode=world.episode, tick=tick, vel=vel, version=0, stamp=0.0, realtime=True)
            ),
        )

    command("r1", -1, (0.0, 0.0))  # no pose yet
    command("r2", 4)
    command("r3", 2)
    rec = RealtimeRecord(state=world.state, late=np.zeros(4, int), stale=np.zeros(4, int), waiting=np.zeros(4, int))
    now = time.monotonic()
    v = world._commands(rec, tick=5, now=now + 0.1, running=[-1] * 4)
    assert rec.waiting.tolist() == [1, 1, 0, 0] and rec.late.tolist() == [0, 0, 0, 1]
    assert v.tolist() == [[0.0, 0.0], [0.0, 0.0], [0.1, 0.0], [0.1, 0.0]]
    v = world._commands(rec, tick=6, now=now + 5.0, running=[-1] * 4)  # long after: r1 still starting
    assert rec.waiting.tolist() == [2, 2, 0, 0] and rec.stale.tolist() == [0, 0, 1, 1] and not v.any()


@pytest.mark.parametrize("sensing", ["robots", "world"])
def test_the_real_time_world_gives_each_pose_a_whole_period_and_announces_where_the_robots_are(net, sensing):
    """Tick k starts no earlier than k periods after the start is out (tick 1 used to follow tick 0
    at once, so every robot was counted waiting for it); with robots sensing each other, the
    episode carries every robot's position (the hint for its cell subscriptions)."""
    from lcv.transport import StopFlag
    from lcv.world.batch import spawns
    from lcv.world.realtime import RealtimeWorld
    from lcv.world.tick import WorldState

    ids = ("r0", "r1", "r2", "r3")
    world = RealtimeWorld(
        MemoryBus(net), SWARM, TASK, ids, WorldState(TASK, *spawns(TASK, [0])), rate_hz=20.0, sensing=sensing
    )
    world.announce()
    episode = [wire.decode(p, k, wire.Episode) for k, p in net.puts if k == K.episode][-1]
    if sensing == "robots":
        assert np.asarray(episode.pos).tolist() == world.state.pos[0].tolist()
    else:
        assert episode.pos is None
    times: list[tuple[int, float]] = []
    world.run(StopFlag(), duration_s=0.3, record=lambda tick, t, state, terms: times.append((tick, t)))
    assert times[0] == (0, 0.0) and len(times) >= 3
    assert all(t >= k * 0.05 - 1e-6 for k, t in times[1:]), times


def test_a_lockstep_tick_answered_in_c_is_the_python_paths_answer_and_the_envelope_holds(net, monkeypatch):
    """With the C kernel, a tick to every robot is read and answered in one call into C: the same
    command as the Python path (decode, checks, lean law) gives another robot, through the same
    envelope (here its acceleration limit); an e-stop or a pending parameter update sends the tick
    to the Python path, which stops the robot or applies the update first."""
    from lcv import kernel

    assert kernel.library() is not None  # the suite needs a C compiler (cc)
    calls: list = []
    answer = kernel.ViewLaw.answer_tick
    monkeypatch.setattr(kernel.ViewLaw, "answer_tick", lambda self, *a: calls.append(answer(self, *a)) or calls[-1])
    ids = ("r0", "r1", "r2", "r3")
    gentle = AgentOptions(max_accel_mps2=2.0)  # 0.2 m/s more per tick of 0.1 s at most
    agents, worlds, nets = [], [], [net, MemoryNetwork()]
    for n in nets:
        worlds.append(MemoryBus(n))
        agents.append(Agent(MemoryBus(n), SWARM, "r0", TASK, TASK.preset, gentle, clock=ManualClock()))
        agents[-1].start()
        worlds[-1].put(
            K.episode,
            wire.encode(
                wire.Episode(
                    episode="e1",
                    task=TASK.id,
                    order="synchronous",
                    steps=10,
                    ids=ids,
                    controller=None,
                    version=0,
                    realtime=False,
                    rate_hz=10.0,
                    scenario=TASK.scenario.to_json(),
                )
            ),
        )
        pump(agents[-1])

    def tick(k: int, who: int = 0, pos=STARTS * 0.5) -> wire.Command:
        worlds[who].put(
            K.tick, wire.encode(wire.Tick(episode="e1", tick=k, robots=None, pos=pos, vel=np.zeros((4, 2))))
        )
        pump(agents[who])
        return commands(nets[who])[-1]

    fast = [tick(k) for k in (1, 2)]
    assert len(calls) == 2 and None not in calls
    python_law = agents[1]._compile(TASK.preset)
    agents[1]._law = (TASK.preset, python_law)
    python_law.answer_tick = lambda *a: None  # type: ignore[method-assign]  # this robot: the Python path
    python = [tick(k, who=1) for k in (1, 2)]
    assert len(calls) == 2 and [c.vel for c in fast] == [c.vel for c in python]
    assert [np.hypot(*c.vel) for c in fast] == pytest.approx([0.2, 0.4])  # the envelope, not the law's 5 m/s
    worlds[0].put(K.params, wire.encode(wire.ParamsUpdate(version=1, controller={"max_speed_mps": 0.1}, at_tick=3)))
    pump(agents[0])
    assert np.hypot(*tick(3).vel) == pytest.approx(0.2) and agents[0].params.version == 1  # 0.4 - 0.2
    assert len(calls) == 2  # the update went the Python way, and applied before the command
    assert np.hypot(*tick(4).vel) == pytest.approx(0.1) and len(calls) == 3  # the new top speed, from C
    worlds[0].put(K.estop, wire.encode(wire.Estop(engaged=True, reason="test")))
    pump(agents[0])
    assert tick(5).vel == (0.0, 0.0) and len(calls) == 3
