"""Tasks of any size, as data: scenario parameters, other robot counts in both engines, the
paper's real-robot run as a scenario, controllers checked against their task, tasks from outside."""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest

from lcv import tasks
from lcv.errors import ConfigError
from lcv.tasks.conformance import check
from lcv.world.batch import run, spawns
from tests.helpers import cli, plain_episode, quiet, run_cli

#: A robot count other than each task's default, and extra settings (the issue's list).
SIZES = {
    "flocking": {"robots": 8},
    "pattern": {"robots": 30},
    "antipodal": {"robots": 6},
    "cohesion": {"robots": 9, "groups": 3},
    "foraging": {"robots": 3},
}
STEPS = {"flocking": 25, "pattern": 15, "antipodal": 100, "cohesion": 60, "foraging": 80}


def test_defaults_are_the_papers_values():
    a = tasks.get("antipodal")
    assert a.scenario.to_json() == {
        "robots": 4,
        "dt_s": 0.1,
        "steps": 100,
        "max_speed_mps": 5.0,
        "sensing_m": 16.0,
        "start_radius_m": 10.0,
        "goal_radius_m": 10.0,
        "goal_tolerance_m": 0.25,
        "leg": "out",
        "arena_m": 12.0,
        "robot_radius_m": 0.0,
        "geofence": False,
    }
    starts, _ = a.spawn(np.random.default_rng(0))
    assert np.array_equal(starts, [[-10.0, 0.0], [10.0, 0.0], [0.0, 10.0], [0.0, -10.0]])
    assert np.array_equal(a.goals, -starts)
    assert tasks.get("flocking").scenario["spawn_m"] == 30
    assert tasks.get("pattern").scenario["spawn_m"] == 40
    assert tasks.get("cohesion").group_of.tolist() == [(i % 3) + 1 for i in range(1, 16)]
    assert len(tasks.get("foraging").environment.points) == 36


def test_antipodal_for_n_robots_swaps_each_with_its_opposite():
    t = tasks.make("antipodal", {"robots": 6})
    starts, _ = t.spawn(np.random.default_rng(0))
    assert starts.shape == (6, 2)
    np.testing.assert_allclose(np.hypot(*starts.T), 10.0)
    np.testing.assert_array_equal(t.goals, -starts)
    assert len({tuple(np.round(p, 9)) for p in starts}) == 6
    odd = tasks.make("antipodal", {"robots": 5})
    assert odd.spawn(np.random.default_rng(0))[0].shape == (5, 2)


def test_derived_spawn_area_grows_with_the_robot_count_and_an_explicit_value_wins():
    assert tasks.make("flocking", {"robots": 160}).scenario["spawn_m"] == 60  # density kept: 30 x sqrt(4)
    assert tasks.make("flocking", {"robots": 160, "spawn_m": 45}).scenario["spawn_m"] == 45
    assert tasks.make("flocking", {"robots": 8}).scenario.explicit == {"robots": 8}


@pytest.mark.parametrize(
    "settings, fragment",
    [
        ({"robts": 3}, "task antipodal-v0 has no parameter 'robts' (did you mean 'robots'?)"),
        ({"dt_s": -0.1}, "dt_s = -0.1: must be greater than 0"),
        ({"robots": "many"}, "'many' is not an integer"),
        ({"robots": 0}, "robots = 0: must be at least 1"),
        ({"sensing_m": "nan"}, "is not a finite number"),
    ],
)
def test_unknown_names_and_out_of_range_values_are_config_errors(settings, fragment):
    with pytest.raises(ConfigError) as e:
        tasks.make("antipodal", settings, {k: f"--set {k}" for k in settings})
    assert fragment in str(e.value)


def test_a_spawn_area_too_small_for_the_robots_is_refused():
    with pytest.raises(ConfigError, match="raise spawn_m"):
        tasks.make("cohesion", {"robots": 30, "spawn_m": 2})


@pytest.mark.parametrize("name", sorted(SIZES))
def test_conformance_at_other_sizes(name):
    check(tasks.make(name, SIZES[name]))


@pytest.mark.parametrize("order", ["sequential", "synchronous"])
@pytest.mark.parametrize("name", sorted(SIZES))
def test_batch_engine_equals_plain_law_at_other_sizes(name, order):
    T = tasks.make(name, SIZES[name])
    pos0, vel0 = spawns(T, [1, 2])
    res = run(T, T.preset, pos0, vel0, order=order, steps=STEPS[name], record=True)
    for b in range(2):
        ref = plain_episode(T, T.preset, pos0[b], vel0[b], order, STEPS[name])
        np.testing.assert_allclose(res.pos[:, b], ref, rtol=0, atol=1e-9)


def test_grid_spawn_is_deterministic_and_fills_the_square():
    T = tasks.make("pattern", {"robots": 30, "spawn": "grid"})
    a, _ = T.spawn(np.random.default_rng(0))
    b, _ = T.spawn(np.random.default_rng(1))
    assert np.array_equal(a, b) and len({tuple(p) for p in a}) == 30
    assert np.abs(a).max() <= T.scenario["spawn_m"]
    check(T)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SIZES))
def test_distributed_equals_batch_at_other_sizes(name, tmp_path):
    """Through real robot processes, both orders, at a robot count other than the default."""
    from lcv.deploy.local import LocalSwarm

    T = tasks.make(name, SIZES[name])
    with LocalSwarm(T, say=quiet, log_dir=tmp_path / "logs") as swarm:
        assert len(swarm.ids) == T.n_robots
        for order in ("sequential", "synchronous"):
            reply = swarm.run_episode(order=order, seed=1, steps=STEPS[name])
            assert reply.ok, reply.error
            ref = run(T, T.preset, *spawns(T, [1]), order=order, steps=STEPS[name], record=True).pos[:, 0]
            np.testing.assert_allclose(reply.pos, ref, rtol=0, atol=1e-9)


def _lab_swap_ok(d: dict) -> None:
    T = tasks.get("antipodal-lab")
    assert d["scenario"]["robots"] == 2 and d["scenario"]["max_speed_mps"] == 0.1
    m = d["metrics"]
    assert m["completed"] and m["final_goal_error_max_m"] <= T.goal_tolerance_m
    assert m["min_separation_m"] >= 2 * T.robot_radius_m and m["touched"] is False


@pytest.mark.parametrize("engine", ["batch", pytest.param("distributed", marks=pytest.mark.slow)])
def test_antipodal_lab_completes_the_swap_in_both_engines(tmp_path, engine):
    r = run_cli("run", "antipodal-lab", "--engine", engine, "--json", "--out", tmp_path / engine)
    assert r.returncode == 0, r.stderr
    _lab_swap_ok(json.loads(r.stdout))


def test_antipodal_lab_is_the_papers_controller():
    lab, paper = tasks.get("antipodal-lab"), tasks.get("antipodal")
    np.testing.assert_allclose(lab.preset.P, 0.2 * paper.preset.P_array, rtol=0, atol=1e-15)
    prox = next(s for s in lab.preset.scalars if s.name == "proximity")
    assert (prox.gain, prox.power) == (0.5, -2.0)
    assert lab.preset.max_speed_mps == 0.1 and lab.dt_s == 0.1 and lab.sensing.range_m == 0.25
    assert lab.goals.tolist() == [[0.5, 0.0], [-0.5, 0.0]]


def test_cli_robots_and_set_reach_the_result(tmp_path):
    r = run_cli(
        "run",
        "antipodal",
        "--robots",
        6,
        "--set",
        "start_radius_m=8",
        "--set",
        "steps=80",
        "--json",
        "--out",
        tmp_path / "o",
    )
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["steps"] == 80 and d["scenario"]["robots"] == 6 and d["scenario"]["start_radius_m"] == 8.0
    assert d["metrics"]["completed"]


def test_scenario_file_then_robots_then_set(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('task = "flocking"\nrobots = 12\nsteps = 30\ninitial_speed_mps = 2.0\n')
    r = run_cli("run", "flocking", "--scenario", f, "--set", "steps=20", "--json", "--out", tmp_path / "o")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert (d["scenario"]["robots"], d["steps"], d["scenario"]["initial_speed_mps"]) == (12, 20, 2.0)
    wrong = tmp_path / "w.toml"
    wrong.write_text('task = "pattern"\n')
    r = run_cli("run", "flocking", "--scenario", wrong, "--out", tmp_path / "w")
    assert r.returncode == 2 and "is a scenario of task pattern" in r.stderr


@pytest.mark.parametrize(
    "args, fragment",
    [
        (("run", "antipodal", "--set", "robts=3"), "has no parameter 'robts' (did you mean 'robots'?)"),
        (("run", "antipodal", "--set", "dt_s=0"), "--set dt_s: dt_s = 0.0: must be greater than 0"),
        (("run", "antipodal", "--set", "novalue"), "expected name=value"),
        (("montecarlo", "antipodal", "--robots", "0", "--trials", 5), "--robots: robots = 0: must be at least 1"),
        (("tune", "antipodal", "--robots", "-2", "--calls", 5), "must be at least 1"),
        (("up", "antipodal", "--set", "spawn=grid"), "has no parameter 'spawn'"),
    ],
)
def test_bad_scenario_arguments_are_one_line_exit_2(tmp_path, args, fragment):
    code, out, err = cli(*args, "--out", tmp_path / "o")
    assert code == 2, out + err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert fragment in err
    assert not (tmp_path / "o").exists()


def test_controller_that_measures_what_the_task_lacks_is_refused_naming_file_and_measure(tmp_path):
    f = tmp_path / "goal.toml"
    f.write_text(
        textwrap.dedent("""
        scalars = [{ name = "bias", of = "one" }]
        vectors = [{ name = "to_goal", of = "goal_unit" }]
        P = [[1.0]]
    """)
    )
    r = run_cli("run", "flocking", "--params", f, "--out", tmp_path / "o")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert str(f) in r.stderr and "'goal_unit'" in r.stderr and "a goal per robot" in r.stderr
    assert "flocking-v0 has none" in r.stderr
    f2 = tmp_path / "points.toml"
    f2.write_text(
        'scalars = [{ name = "c", of = "closest_point_counter" }]\n'
        'vectors = [{ name = "o", of = "origin_unit" }]\nP = [[1.0]]\n'
    )
    r = run_cli("up", "antipodal", "--params", f2, "--out", tmp_path / "u")
    assert r.returncode == 2 and "search points" in r.stderr and "closest_point_counter" in r.stderr


USER_TASK = '''
"""A task from outside lcv: robots gather at the origin."""
import numpy as np
from lcv.config import controller_from_dict
from lcv.measures import Sensing, norm
from lcv.scenario import Param
from lcv.tasks import register
from lcv.tasks.base import Task, TaskDef, common_params, min_separation, square_spawn, spawn_params

PRESET = controller_from_dict({
    "max_speed_mps": 1.0,
    "scalars": [{"name": "d", "of": "origin_distance"}, {"name": "b", "of": "one"}],
    "vectors": [{"name": "home", "of": "origin_unit"}, {"name": "away", "of": "nn_unit"}],
    "P": [[1.0, 0.0], [0.0, -0.2]]}, where="gather preset")

def spawn(task, rng):
    return square_spawn(task, rng), np.zeros((task.n_robots, 2))

def cost(task, pos, env):
    return {"spread": norm(pos).sum(axis=-1)}

def metrics(traj):
    return {"final_spread_m": float(norm(traj.pos[-1]).mean()), "min_separation_m": min_separation(traj.pos)}

def build(defn, s):
    return Task(id=defn.id, summary=defn.summary, n_robots=int(s["robots"]), dt_s=float(s["dt_s"]),
                steps=int(s["steps"]), sensing=Sensing(range_m=float(s["sensing_m"])), preset=PRESET,
                spawn_rule=spawn, metrics=metrics, arena_m=float(s["arena_m"]),
                max_speed_mps=float(s["max_speed_mps"]), scenario=s, cost=cost, cost_note="sum of distances")

TASK = TaskDef(id="gather-v0", summary="robots gather at the origin",
               params=common_params(6, 0.1, 50, 1.0, 3.0, arena_m=12.0, own=spawn_params(8)), build=build)
'''


def _user_package(tmp_path, entry_point: bool):
    pkg = tmp_path / "site"
    pkg.mkdir()
    (pkg / "gathertask.py").write_text(USER_TASK + ("" if entry_point else "register(TASK)\n"))
    if entry_point:
        dist = pkg / "gathertask-0.1.dist-info"
        dist.mkdir()
        (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: gathertask\nVersion: 0.1\n")
        (dist / "entry_points.txt").write_text("[lcv.tasks]\ngather = gathertask:TASK\n")
    return pkg


@pytest.mark.slow
@pytest.mark.parametrize("how", ["task-module", "entry-point"])
def test_a_task_from_outside_runs_through_lcv_run_and_passes_conformance(tmp_path, how):
    import os

    pkg = _user_package(tmp_path, entry_point=how == "entry-point")
    env = dict(os.environ, PYTHONPATH=f"{pkg}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    pre = ("--task-module", "gathertask") if how == "task-module" else ()
    r = run_cli(*pre, "run", "gather", "--robots", 4, "--json", "--out", tmp_path / "o", env=env)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["task"] == "gather-v0" and d["scenario"]["robots"] == 4 and d["cost"] > 0
    assert d["metrics"]["final_spread_m"] < 8.0
    code = (
        "from lcv import tasks; from lcv.tasks.conformance import check; "
        + ("tasks.load_modules(['gathertask']); " if how == "task-module" else "")
        + "check(tasks.make('gather', {'robots': 5})); print('conforms')"
    )
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert out.stdout.strip() == "conforms", out.stderr
    if how == "task-module":  # its child processes see the task too (LCV_TASK_MODULES)
        batch = json.loads(run_cli(*pre, "run", "gather", "--json", "--out", tmp_path / "b", env=env).stdout)
        r = run_cli(
            *pre, "run", "gather", "--engine", "distributed", "--json", "--out", tmp_path / "d", env=env, timeout=120
        )
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["cost"] == pytest.approx(batch["cost"], abs=1e-9)


def test_a_missing_task_module_is_one_line_exit_2(tmp_path):
    r = run_cli("--task-module", "no_such_module_xyz", "tasks")
    assert r.returncode == 2 and "no_such_module_xyz" in r.stderr and len(r.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_up_flocking_with_8_robots_runs_through_8_processes(tmp_path):
    r = run_cli("up", "flocking", "--robots", 8, "--set", "steps=40", "--out", tmp_path / "up", timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    d = json.loads((tmp_path / "up" / "result.json").read_text())
    assert d["scenario"]["robots"] == 8 and d["steps"] == 40 and d["engine"] == "distributed"
    assert len(list((tmp_path / "up" / "logs").glob("r*.log"))) == 8
    assert "flocking-v0: lockstep through robot processes, sequential order, 40 ticks" in r.stdout


def test_the_back_leg_of_the_swap_leads_every_robot_to_its_start():
    out, back = tasks.make("antipodal-lab", {}), tasks.make("antipodal-lab", {"leg": "back"})
    starts, _ = back.spawn(np.random.default_rng(0))
    assert np.array_equal(back.goals, starts) and np.array_equal(out.goals, [[0.5, 0.0], [-0.5, 0.0]])
    with pytest.raises(ConfigError, match="leg = 'sideways': choose one of out, back"):
        tasks.make("antipodal-lab", {"leg": "sideways"})
