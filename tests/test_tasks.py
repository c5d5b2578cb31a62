"""The five tasks: registry, conformance, golden figures, behaviour, engine equivalence."""

from __future__ import annotations

import multiprocessing
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lcv import kernel, tasks
from lcv.errors import UnknownNameError
from lcv.tasks.conformance import check
from lcv.world import batch
from lcv.world.batch import run, run_parallel, spawns, worker_pool
from lcv.world.tick import WorldState, run_levels
from tests.helpers import plain_episode, process_running

SEEDS = range(6)


def test_registry_resolves_names_and_versions():
    assert tasks.get("antipodal").id == "antipodal-v0"
    assert tasks.get("antipodal-v0") is tasks.get("antipodal")
    assert tasks.names() == ["flocking", "cohesion", "pattern", "antipodal", "foraging", "antipodal-lab"]
    with pytest.raises(UnknownNameError, match="did you mean 'antipodal'"):
        tasks.get("antipodel")


@pytest.mark.parametrize("name", tasks.names())
def test_conformance(name):
    check(tasks.get(name))


@pytest.mark.parametrize("order, golden", [("sequential", 265.381), ("synchronous", 291.107)])
def test_antipodal_golden_figure(order, golden):
    T = tasks.get("antipodal")
    r = run(T, T.preset, *spawns(T, [0]), order=order)
    assert r.cost[0] == pytest.approx(golden, abs=1e-3)
    assert r.cost_terms["not_at_goal"][0] + r.cost_terms["proximity"][0] == pytest.approx(r.cost[0])


def test_robots_that_never_move_cost_about_400():
    """The histogram's spike: 4 robots x 100 ticks away from goal, plus each robot's fixed
    neighbour at 10 sqrt 2 m (20 / 200 per robot per tick)."""
    T = tasks.get("antipodal")
    r = run(T, T.preset, *spawns(T, [0]), P=np.zeros(T.preset.shape))
    assert r.cost_terms["not_at_goal"][0] == 400.0
    assert r.cost_terms["proximity"][0] == pytest.approx(100 * 4 * 20 / 200)


def _episodes(name, order):
    """(metrics, result) of each seed's episode. The seeds run as one batch, in a seventh to two
    thirds of the time of a run per seed: rows are independent, bitwise those of one-row runs (the
    conformance and engine-equivalence tests hold the engine to it; for these very episodes,
    every task and order, it was checked when the batch replaced a run per seed)."""
    T = tasks.get(name)
    r = run(T, T.preset, *spawns(T, list(SEEDS)), order=order, record=True)
    for b in range(len(SEEDS)):
        yield T.metrics(r.trajectory(T, b)), r


# Thresholds were picked from measured values over seeds 0-5, both orders (see the issue note):
# flocking local polarization >= 0.998, nn mean 2.9-4.6 m, min separation >= 0.149 m;
# cohesion 3-4 clusters, inter/intra ratio 3.97-16; pattern 7-11 spokes, 78-94 % in spokes;
# antipodal completes with >= 3.77 m separation; foraging visits >= 88.9 % of points.
ORDERS = ["sequential", "synchronous"]


@pytest.mark.slow
@pytest.mark.parametrize("order", ORDERS)
def test_flocking_aligns_and_keeps_spacing(order):
    for m, _ in _episodes("flocking", order):
        assert m["local_polarization"] > 0.95
        assert 2.0 < m["nn_distance_mean_m"] < 5.5
        assert m["min_separation_m"] > 0.1


@pytest.mark.slow
@pytest.mark.parametrize("order", ORDERS)
def test_cohesion_gathers_groups_apart(order):
    ms = [m for m, _ in _episodes("cohesion", order)]
    for m in ms:
        assert m["same_group_clusters"] <= 4
        assert m["inter_intra_ratio"] > 3.5 > 1.0 > m["initial_inter_intra_ratio"]
    assert np.median([m["same_group_clusters"] for m in ms]) <= 4
    assert any(m["same_group_clusters"] == 3 for m in ms)


@pytest.mark.slow
@pytest.mark.parametrize("order", ORDERS)
def test_pattern_forms_spokes(order):
    for m, _ in _episodes("pattern", order):
        assert m["spokes"] >= 6
        assert m["robots_in_spokes_fraction"] >= 0.75


@pytest.mark.parametrize("order", ORDERS)
def test_antipodal_completes_without_contact(order):
    m, _ = next(_episodes("antipodal", order))
    assert m["completed"] and m["ticks_to_complete"] < 60
    assert m["min_separation_m"] > 3.0


@pytest.mark.slow
@pytest.mark.parametrize("order", ORDERS)
def test_foraging_visits_most_points(order):
    for m, _ in _episodes("foraging", order):
        assert m["visited_fraction"] >= 0.85
        assert m["mean_idleness"] < 0.6 * 200  # far below never-visited points (200)


EQUIV_STEPS = {"flocking": 25, "cohesion": 60, "pattern": 15, "antipodal": 100, "foraging": 100, "antipodal-lab": 200}


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("name", tasks.names())
def test_batch_engine_equals_plain_per_robot_law(name, order):
    """Vectorised over 3 parameter sets x N robots vs a plain loop, robot by robot."""
    T = tasks.get(name)
    steps = EQUIV_STEPS[name]
    rng = np.random.default_rng(7)
    Ps = np.stack([T.preset.P_array, T.preset.P_array * 0.9, T.preset.P_array + rng.normal(0, 0.01, T.preset.shape)])
    pos0, vel0 = spawns(T, [3, 3, 4])
    res = run(T, T.preset, pos0, vel0, P=Ps, order=order, steps=steps, record=True)
    for b in range(3):
        ref = plain_episode(T, T.preset.with_P(Ps[b]), pos0[b], vel0[b], order, steps)
        np.testing.assert_allclose(res.pos[:, b], ref, rtol=0, atol=1e-9)


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("name", tasks.names())
def test_a_tick_scored_later_is_the_tick_scored_at_once(name, order):
    """The lockstep world scores a tick while the robots compute the next one (end_tick with
    defer_score, then score() after the next snapshot went out): trajectory, environment, cost
    terms and totals are bitwise those of scoring at once, and nothing moves unscored."""
    T = tasks.get(name)
    pos0, vel0 = spawns(T, [5])

    P = T.preset.P_array[None, None]

    def episode(deferred: bool) -> WorldState:
        state = WorldState(T, pos0, vel0, record=True)
        for tick in range(12):

            def command(J, tick=tick):
                if deferred and tick % 3:  # sometimes scored before the robots answer, else by move()
                    state.score()
                return T.command(T.preset, state.view(J), P)

            run_levels(state, order, command, defer_score=deferred)
        return state

    now, later = episode(False), episode(True)
    a, b = now.recorded(), later.recorded()
    for k in ("pos", "vel"):
        assert np.array_equal(a[k], b[k])
    for k in ("terms", "env"):
        assert a[k].keys() == b[k].keys() and all(np.array_equal(a[k][name], b[k][name]) for name in a[k])
    assert {k: v.tolist() for k, v in now.totals.items()} == {k: v.tolist() for k, v in later.totals.items()}
    assert later.ticks == now.ticks == 12 and later.score() == {}  # scored once, never twice


@pytest.mark.parametrize("law", ["c", "numpy"])
def test_parallel_batch_is_identical_to_one_call(monkeypatch, law):
    """Rows split over threads (the C kernel) or worker processes (numpy): the same costs."""
    if law == "numpy":
        monkeypatch.setattr(kernel, "library", lambda: None)
    else:  # threads: no worker process is asked for
        monkeypatch.setattr(batch, "worker_pool", lambda n: pytest.fail("the C kernel's rows went to processes"))
    T = tasks.get("antipodal")
    assert (kernel.for_task(T, T.preset) is None) == (law == "numpy")
    P = np.random.default_rng(0).uniform(-1, 1, (2400,) + T.preset.shape)
    pos0, vel0 = spawns(T, [0] * 2400)
    a = run(T, T.preset, pos0, vel0, P=P).cost
    b = run_parallel(T, T.preset, pos0, vel0, P=P, workers=2, min_rows_per_worker=1000).cost
    assert np.array_equal(a, b)


@pytest.mark.slow
def test_parallel_batch_survives_a_killed_worker(monkeypatch):
    monkeypatch.setattr(kernel, "library", lambda: None)  # numpy's law: rows go to worker processes
    T = tasks.get("antipodal")
    P = np.random.default_rng(1).uniform(-1, 1, (2000,) + T.preset.shape)
    pos0, vel0 = spawns(T, [0] * 2000)
    a = run(T, T.preset, pos0, vel0, P=P).cost
    worker_pool(2)[0].submit(int).result(timeout=60)  # workers up
    victims = multiprocessing.active_children()
    assert victims
    for proc in victims:
        os.kill(proc.pid, signal.SIGKILL)
        proc.join(timeout=10)
    b = run_parallel(T, T.preset, pos0, vel0, P=P, workers=2, min_rows_per_worker=1000).cost
    assert np.array_equal(a, b)
    c = run_parallel(T, T.preset, pos0, vel0, P=P, workers=2, min_rows_per_worker=1000).cost
    assert np.array_equal(a, c)  # and the pool works again afterwards


@pytest.mark.slow
def test_batch_workers_exit_when_their_parent_is_killed(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(
        "import multiprocessing, time\n"
        "from lcv.world.batch import worker_pool\n"
        "if __name__ == '__main__':\n"
        "    worker_pool(2)[0].submit(int).result(timeout=60)\n"
        "    print(*[p.pid for p in multiprocessing.active_children()], flush=True)\n"
        "    time.sleep(120)\n"
    )
    parent = subprocess.Popen(
        [sys.executable, str(script)],
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    workers = []
    try:
        workers = [int(w) for w in parent.stdout.readline().split()]
        assert workers
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and any(process_running(w) for w in workers):
            time.sleep(0.1)
        assert not any(process_running(w) for w in workers), "orphaned batch workers still running"
    finally:
        for pid in [parent.pid] + workers:
            if process_running(pid):
                os.kill(pid, signal.SIGKILL)
        parent.stdout.close()


def test_switch_at_tick_k_equals_old_then_new():
    T = tasks.get("antipodal")
    new = T.preset.P_array * 1.5
    pos0, vel0 = spawns(T, [0])
    switched = run(T, T.preset, pos0, vel0, switches={40: new}, record=True)
    before = run(T, T.preset, pos0, vel0, steps=40, record=True)
    after = run(T, T.preset, before.pos[-1], before.vel[-1], P=new, steps=60, record=True)
    assert np.array_equal(switched.pos[:41], before.pos)
    assert np.array_equal(switched.pos[40:], after.pos)
