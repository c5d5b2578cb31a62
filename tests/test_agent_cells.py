"""The agent's range-limited subscription: the subscribed cells always cover the sensing disc."""

from __future__ import annotations

import numpy as np

from agent.node import CELLS_PER_RANGE, Agent
from lcv import tasks, wire
from lcv.keys import cells_within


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
        agent.own_pose = (wire.Pose(id="r0", stamp=float(step), pos=tuple(pos), vel=(0.0, 0.0), group=0), 0.0)
        before = agent._cells_at
        agent._follow_cells()
        recomputed += agent._cells_at != before
        need = {agent.keys.cell_poses(c) for c in cells_within(pos[0], pos[1], R, cell_m)}
        assert need <= bus.subscribed, f"step {step}: cells {need - bus.subscribed} not subscribed"
        assert set(agent._cells.values()) == bus.subscribed
        assert agent._pose_key == agent.keys.robot_pose("r0", (int(np.floor(pos[0] / cell_m)),
                                                                int(np.floor(pos[1] / cell_m))))
    assert recomputed < 400 * 0.6  # the cell set is not recomputed on every step
