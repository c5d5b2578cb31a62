"""lcv status: one table of a running real-time swarm, through its secured wire (observer)."""

from __future__ import annotations

import json
import time

import pytest

from lcv import tasks
from lcv.deploy.estop import set_estop
from lcv.deploy.local import LocalSwarm
from lcv.transport import Bus
from tests.helpers import quiet, run_cli

pytestmark = pytest.mark.slow


def test_status_shows_every_robot_the_world_and_the_estop(tmp_path):
    # 80 m from its goal and driving straight at it (P: the goal term alone, above the top speed):
    # every robot cruises at its top speed for 16 s, whenever the status is read (a busy host's
    # slow start included)
    task = tasks.make("antipodal", {"start_radius_m": 40.0})
    params = tmp_path / "straight.toml"
    params.write_text("P = [[0.0, 0.0, 0.8], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]\n")
    with LocalSwarm(
        task,
        say=quiet,
        realtime=True,
        swarm="statust",
        log_dir=tmp_path / "logs",
        world_args=("--duration", "30", "--out", str(tmp_path / "rt")),
        params=str(params),
    ) as swarm:
        time.sleep(3.0)
        r = run_cli("status", "--swarm", "statust", "--json")
        assert r.returncode == 0, r.stderr
        s = json.loads(r.stdout)
        assert sorted(s["robots"]) == list(swarm.ids) and s["estop_ledger"] is False
        assert s["world"]["tick"] > 5 and s["world"]["rate_hz"] == 10.0
        for row in s["robots"].values():
            assert row["alive"] and row["version"] == 0 and 0 <= row["command_age_s"] < 0.5
            assert row["speed_mps"] == pytest.approx(5.0) and not row["estopped"]
        with Bus(swarm.options("operator")) as op:
            assert sorted(set_estop(op, "statust", True, "test")["confirmed"]) == list(swarm.ids)
        time.sleep(0.3)
        s = json.loads(run_cli("status", "--swarm", "statust", "--json").stdout)
        assert s["estop_ledger"] is True and s["world"]["estop"] is True
        assert all(row["estopped"] and row["speed_mps"] == 0.0 for row in s["robots"].values())
        r = run_cli("status", "--swarm", "statust", "--watch", 0.2, "--count", 2)
        assert r.returncode == 0 and r.stdout.count("swarm statust:") == 2 and "E-STOP ENGAGED" in r.stdout
