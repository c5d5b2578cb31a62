"""The agent's range-limited subscription: the subscribed cells always cover the sensing disc, from
the position the episode announces until the robot's own pose."""

from __future__ import annotations

import numpy as np
import pytest

from lcv import tasks, wire
from lcv.agent.node import CELLS_PER_RANGE, Agent, AgentOptions
from lcv.keys import Keys, cells_within
from lcv.transport import ManualClock
from lcv.transport.memory import MemoryBus, MemoryNetwork


class CellBus:
    """Records what the agent subscribes to (only the calls _follow_cells makes)."""

    def __init__(self):
        self.subscribed: set[str] = set()

    def subscribe_pull(self, keyexpr):
        self.subscribed.add(keyexpr)
        return keyexpr

    def unsubscribe(self, handle):
        self.subscribed.discard(handle)

    def forget_publisher(self, key):
        pass


def test_subscribed_cells_cover_the_sensing_disc_along_a_path():
    T = tasks.get("pattern")
    bus = CellBus()
    agent = Agent(bus, "s", "r0", T, T.preset)
    R = T.sensing.range_m
    cell_m = R / CELLS_PER_RANGE
    rng = np.random.default_rng(0)
    pos = np.zeros(2)
    recomputed = 0
    for step in range(400):
        pos = pos + rng.normal(0.0, 0.6, 2)  # up to a few metres a step, crossing many cells
        own = wire.Pose(id="r0", stamp=float(step), pos=tuple(pos), vel=(0.0, 0.0), group=0)
        agent.own_pose = (own, agent.clock.monotonic())
        before = agent._cells_at
        agent._follow_cells()
        recomputed += agent._cells_at != before
        need = {agent.keys.cell_poses(c) for c in cells_within(pos[0], pos[1], R, cell_m)}
        assert need <= bus.subscribed, f"step {step}: cells {need - bus.subscribed} not subscribed"
        assert set(agent._cells.values()) == bus.subscribed
        assert agent._pose_key == agent.keys.robot_pose(
            "r0", (int(np.floor(pos[0] / cell_m)), int(np.floor(pos[1] / cell_m)))
        )
    assert recomputed < 400 * 0.6  # the cell set is not recomputed on every step


def _announce(world: MemoryBus, pos) -> None:
    T = tasks.get("pattern")
    world.put(
        Keys("s").episode,
        wire.encode(
            wire.Episode(
                episode="e1",
                task=T.id,
                order="realtime",
                steps=-1,
                ids=tuple(f"r{i}" for i in range(T.n_robots)),
                controller=None,
                version=0,
                realtime=True,
                rate_hz=10.0,
                scenario=T.scenario.to_json(),
                pos=pos,
            )
        ),
    )


class ReadyAfterCells(MemoryBus):
    """A memory bus that notes how many cells the agent had subscribed to when it answered."""

    def __init__(self, network: MemoryNetwork):
        super().__init__(network)
        self.agent: Agent | None = None
        self.cells_at_ready: list[int] = []

    def put(self, key: str, payload: bytes, reliable: bool = True) -> None:
        if key == Keys("s").ready("r0") and self.agent is not None:
            self.cells_at_ready.append(len(self.agent._cells))
        super().put(key, payload, reliable)


def test_a_robot_subscribes_around_the_announced_position_before_it_answers_then_follows_its_pose():
    """Real time: the episode says where the world has each robot, so every robot declares its
    cell subscriptions while the world waits for answers, not all at once on the first tick."""
    T = tasks.get("pattern")
    net = MemoryNetwork()
    bus = ReadyAfterCells(net)
    agent = bus.agent = Agent(bus, "s", "r0", T, T.preset, AgentOptions(), clock=ManualClock())
    agent.start()
    R = T.sensing.range_m
    cell_m = R / CELLS_PER_RANGE
    pos = np.zeros((T.n_robots, 2))
    pos[0] = (31.0, -22.0)
    _announce(MemoryBus(net), pos)
    while not agent.inbox.empty():
        agent.step(agent.inbox.get_nowait())
    need = {agent.keys.cell_poses(c) for c in cells_within(31.0, -22.0, R, cell_m)}
    assert need <= {agent.keys.cell_poses(c) for c in agent._cells}
    assert bus.cells_at_ready and bus.cells_at_ready[0] == len(agent._cells) > 0  # subscribed, then answered
    before = dict(agent._cells)
    agent.own_pose = (wire.Pose(id="r0", stamp=0.0, pos=(31.1, -22.0), vel=(0.0, 0.0)), agent.clock.monotonic())
    agent._follow_cells()  # its own pose, a little off the hint: the same subscriptions
    assert agent._cells == before
    agent.own_pose = (wire.Pose(id="r0", stamp=1.0, pos=(-40.0, 10.0), vel=(0.0, 0.0)), agent.clock.monotonic())
    agent._follow_cells()  # far from the hint: its own pose decides
    assert {agent.keys.cell_poses(c) for c in cells_within(-40.0, 10.0, R, cell_m)} <= {
        agent.keys.cell_poses(c) for c in agent._cells
    }


@pytest.mark.parametrize("pos", [np.zeros((3, 2)), np.full((100, 2), 1e9)], ids=["wrong shape", "beyond 1e7 m"])
def test_an_unusable_announced_position_is_ignored_with_a_warning_and_the_robot_still_answers(pos, caplog):
    T = tasks.get("pattern")
    net = MemoryNetwork()
    agent = Agent(MemoryBus(net), "s", "r0", T, T.preset, AgentOptions(), clock=ManualClock())
    agent.start()
    _announce(MemoryBus(net), pos)
    while not agent.inbox.empty():
        agent.step(agent.inbox.get_nowait())
    ready = [wire.decode(p, k, wire.Ready) for k, p in net.puts if k == Keys("s").ready("r0")]
    assert ready and ready[-1].error is None and agent._cells == {}
    assert "ignored its position" in caplog.text


@pytest.mark.parametrize("mode", ["lockstep", "world sensing"])
def test_a_robot_drops_its_cell_subscriptions_for_an_episode_that_needs_none(mode):
    """After a real-time episode with robots hearing each other, a lockstep episode or one where the
    world senses leaves every cell and the pose publisher; a stale own pose is not where the robot
    is, so the next real-time episode's hint decides where it subscribes."""
    T = tasks.get("pattern")
    net = MemoryNetwork()
    world = MemoryBus(net)
    clock = ManualClock()
    agent = Agent(MemoryBus(net), "s", "r0", T, T.preset, AgentOptions(), clock=clock)
    agent.start()

    def run(**kw) -> None:
        world.put(
            Keys("s").episode,
            wire.encode(
                wire.Episode(
                    task=T.id,
                    ids=tuple(f"r{i}" for i in range(T.n_robots)),
                    controller=None,
                    version=0,
                    rate_hz=10.0,
                    scenario=T.scenario.to_json(),
                    **kw,
                )
            ),
        )
        while not agent.inbox.empty():
            agent.step(agent.inbox.get_nowait())

    pos = np.zeros((T.n_robots, 2))
    run(episode="e1", order="realtime", steps=-1, realtime=True, pos=pos)
    agent.own_pose = (wire.Pose(id="r0", stamp=0.0, pos=(0.0, 0.0), vel=(0.0, 0.0)), clock.monotonic())
    agent._follow_cells()
    assert agent._cells and agent._pose_key is not None
    cells = {agent.keys.cell_poses(c) for c in agent._cells}
    assert cells <= {h.keyexpr for h in net.handles("pull")}
    if mode == "lockstep":
        run(episode="e2", order="synchronous", steps=10, realtime=False)
    else:
        run(episode="e2", order="realtime", steps=-1, realtime=True, sensing="world")
    assert agent._cells == {} and agent._pose_key is None
    assert not cells & {h.keyexpr for h in net.handles("pull")}  # undeclared, not only forgotten
    clock.advance(10.0)  # the old pose is stale: the new episode's hint decides
    pos[0] = (60.0, 60.0)
    run(episode="e3", order="realtime", steps=-1, realtime=True, pos=pos)
    R = T.sensing.range_m
    assert {agent.keys.cell_poses(c) for c in cells_within(60.0, 60.0, R, R / CELLS_PER_RANGE)} <= {
        agent.keys.cell_poses(c) for c in agent._cells
    }


def test_a_robot_that_fell_behind_decodes_only_each_neighbours_newest_pose(monkeypatch):
    """Poses waiting in the cell subscriptions: per key only the last is decoded (a backlog costs
    no decoding), and of a neighbour heard in two cells (it crossed from one to the other) the
    pose with the higher stamp is the one the robot uses, whichever cell is read first."""
    import lcv.agent.node as node

    T = tasks.get("pattern")
    net = MemoryNetwork()
    world = MemoryBus(net)
    agent = Agent(MemoryBus(net), "s", "r0", T, T.preset, AgentOptions(), clock=ManualClock())
    agent.start()
    _announce(world, np.zeros((T.n_robots, 2)))
    while not agent.inbox.empty():
        agent.step(agent.inbox.get_nowait())
    k = Keys("s")
    a, b = (0, 0), (-1, 0)
    assert {k.cell_poses(a), k.cell_poses(b)} <= {k.cell_poses(c) for c in agent._cells}

    def pose(rid: str, stamp: float, cell) -> None:
        world.put(
            k.robot_pose(rid, cell),
            wire.encode(wire.Pose(id=rid, stamp=stamp, pos=(-0.1, 0.5 + stamp / 100), vel=(0.0, 0.0), group=0)),
        )

    for stamp in range(1, 31):  # 30 periods of r1 in cell a, unread
        pose("r1", float(stamp), a)
    pose("r1", 29.5, b)  # an older pose of r1's, in the other cell
    pose("r2", 5.0, a)
    pose("r2", 6.0, b)  # r2 moved from a to b: its newer pose is in b
    decoded = []
    real = node.decode_or_warn
    monkeypatch.setattr(node, "decode_or_warn", lambda p, key, *a: decoded.append(key) or real(p, key, *a))
    agent._pull_neighbours(agent.clock.monotonic())
    fresh = agent.table.fresh(agent.clock.monotonic())
    assert (fresh["r1"].stamp, fresh["r2"].stamp) == (30.0, 6.0)
    assert fresh["r1"].pos == (-0.1, 0.8)
    assert sorted(decoded) == sorted({k.robot_pose(r, c) for r in ("r1", "r2") for c in (a, b)})  # 4, not 33
