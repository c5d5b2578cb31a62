"""The lcv command: results as JSON, pictures on disk, one-line errors with exit code 2."""

from __future__ import annotations

import json

import pytest

from tests.helpers import cli, run_cli


@pytest.mark.parametrize("order, golden", [("sequential", 265.381), ("synchronous", 291.107)])
def test_run_antipodal_json(tmp_path, order, golden):
    r = run_cli("run", "antipodal", "--engine", "batch", "--order", order, "--json", "--out", tmp_path)
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)
    assert data["cost"] == pytest.approx(golden, abs=1e-3)
    assert set(data["cost_terms"]) == {"not_at_goal", "proximity"}
    assert data["order"] == order and data["engine"] == "batch" and data["seed"] == 0
    assert data["metrics"]["completed"] is True
    assert (tmp_path / "trajectory.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "result.json").read_text())["cost"] == data["cost"]


def test_tasks_show_prints_a_params_file_that_reproduces_the_preset(tmp_path):
    r = run_cli("tasks", "show", "antipodal")
    assert r.returncode == 0, r.stderr
    line = next(x for x in r.stdout.splitlines() if x.startswith("P = "))
    assert line == "P = [[-0.01, 0.0, 0.8], [0.0, 0.05, 0.0], [0.0, -0.1, -0.1], [0.0, 0.1, 0.0]]"
    params = tmp_path / "p.toml"
    params.write_text(line + "\n")
    r = run_cli("run", "antipodal", "--params", params, "--json", "--out", tmp_path / "o")
    assert json.loads(r.stdout)["cost"] == pytest.approx(265.381, abs=1e-3)
    listing = run_cli("tasks")
    for name in ("flocking", "cohesion", "pattern", "antipodal", "foraging"):
        assert name in listing.stdout


def test_montecarlo_json_and_histogram(tmp_path):
    r = run_cli(
        "montecarlo",
        "antipodal",
        "--trials",
        500,
        "--low",
        -1,
        "--high",
        1,
        "--seed",
        3,
        "--mark",
        253.4,
        "--json",
        "--out",
        tmp_path,
    )
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["trials"] == 500 and d["seed"] == 3
    assert d["min"] <= d["percentiles"]["25"] <= d["median"] <= d["percentiles"]["75"] <= d["max"]
    assert 0.0 <= d["fraction_below_threshold"] <= 1.0
    assert d["preset_cost"] == pytest.approx(265.381, abs=1e-3)
    assert (tmp_path / "histogram.png").stat().st_size > 10_000


def test_run_other_tasks_write_metrics(tmp_path):
    r = run_cli("run", "cohesion", "--steps", 50, "--json", "--out", tmp_path)
    d = json.loads(r.stdout)
    assert d["cost"] is None and d["steps"] == 50 and "same_group_clusters" in d["metrics"]

    assert "geofence_held" not in d  # no fence in the paper's scenario


def test_run_reports_what_the_robots_geofence_held(tmp_path):
    fence = ("--set", "geofence=true", "--set", "arena_m=12.5")
    d = json.loads(run_cli("run", "cohesion", *fence, "--steps", 40, "--json", "--out", tmp_path / "j").stdout)
    assert len(d["geofence_held"]) == 15 and sum(d["geofence_held"]) > 0
    r = run_cli("run", "cohesion", *fence, "--steps", 40, "--out", tmp_path / "t")
    assert f"geofence (12.5 m): held {sum(d['geofence_held'])} commands of" in r.stdout


BAD = {
    "malformed.toml": ("P = [[1, 2", "invalid TOML"),
    "shape.toml": ("P = [[1, 2], [3, 4]]", "has shape 2x2, expected 4 x 3"),
    "nan.toml": ("P = [[nan, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0]]", "P[0][0]: nan is not a finite number"),
    "measure.toml": (
        'scalars = [{ name = "d", of = "goal_distanse" }]\nP = [[1], [1], [1], [1]]',
        "unknown scalar measurement 'goal_distanse' (did you mean 'goal_distance'?)",
    ),
    "typo.toml": ("max_sped_mps = 3.0", "unknown key 'max_sped_mps' (did you mean 'max_speed_mps'?)"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_params_file_is_one_line_exit_2(tmp_path, name):
    text, fragment = BAD[name]
    f = tmp_path / name
    f.write_text(text + "\n")
    r = run_cli("run", "antipodal", "--params", f, "--out", tmp_path / "o")
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert str(f) in r.stderr and fragment in r.stderr
    assert not (tmp_path / "o").exists()  # nothing half-written


@pytest.mark.parametrize(
    "args, fragment",
    [
        (("run", "antipodel"), "unknown task 'antipodel' (did you mean 'antipodal'?)"),
        (("montecarlo", "flocking", "--trials", 10), "has no cost"),
        (("montecarlo", "antipodal", "--low", 1, "--high", -1), "must be below"),
        (("run", "antipodal", "--steps", 0), "--steps 0: must be at least 1"),
    ],
)
def test_bad_arguments_are_one_line_exit_2(tmp_path, args, fragment):
    r = run_cli(*args, "--out", tmp_path)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and fragment in r.stderr


@pytest.mark.slow
def test_an_earlier_run_is_never_overwritten(tmp_path):
    first = run_cli("run", "antipodal", "--steps", 5, "--json", "--out", tmp_path / "o")
    assert first.returncode == 0, first.stderr
    again = run_cli("run", "antipodal", "--steps", 5, "--json", "--out", tmp_path / "o")
    assert again.returncode == 2 and "holds the results of an earlier run" in again.stderr
    forced = run_cli("run", "antipodal", "--steps", 7, "--json", "--out", tmp_path / "o", "--force")
    assert forced.returncode == 0 and json.loads(forced.stdout)["steps"] == 7
    # default folders: a fresh one per run, in the working directory's out/
    for _ in range(2):
        r = run_cli("run", "antipodal", "--steps", 3, "--json", cwd=tmp_path)
        assert r.returncode == 0, r.stderr
    assert (tmp_path / "out" / "antipodal-batch-sequential-s0" / "result.json").exists()
    assert (tmp_path / "out" / "antipodal-batch-sequential-s0-2" / "result.json").exists()


@pytest.mark.parametrize(
    "args, fragment",
    [
        (("run", "antipodal", "--seed", -1), "--seed -1: must be 0 or more"),
        (("run", "antipodal", "--steps", "-3"), "--steps -3: must be at least 1"),
        (("montecarlo", "antipodal", "--trials", 0), "--trials 0: must be at least 1"),
        (("montecarlo", "antipodal", "--low", "nan"), "--low nan: must be a finite number"),
        (("tune", "antipodal", "--calls", 0), "--calls 0: must be at least 1"),
        (("tune", "antipodal", "--episodes", 0), "--episodes 0: must be at least 1"),
        (("up", "antipodal", "--realtime", "--rate", 0), "--rate 0: must be greater than 0"),
        (("up", "antipodal", "--realtime", "--duration", -3), "--duration -3: must be greater than 0"),
        (("world", "--swarm", "x", "--task", "antipodal", "--tick-timeout", "inf"), "must be a finite number"),
        (("agent", "--swarm", "x", "--id", "r0", "--task", "antipodal", "--stale", 0), "--stale 0: must be"),
        (("agent", "--swarm", "x", "--id", "r0", "--task", "antipodal", "--cpu", 4096), "--cpu 4096: this process may"),
        (("experiment", "foraging", "--calls", 5), "--calls must be at least 12"),
    ],
)
def test_bad_numbers_on_every_command_are_one_line_exit_2(tmp_path, args, fragment):
    code, out, err = cli(*args, cwd=tmp_path)
    assert code == 2, out + err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert fragment in err
    assert not (tmp_path / "out").exists()  # refused before any work


@pytest.mark.parametrize(
    "command",
    [
        ("run", "antipodal"),
        ("montecarlo", "antipodal", "--trials", 5),
        ("tune", "antipodal", "--calls", 12),
        ("up", "antipodal"),
    ],
)
def test_an_unusable_out_is_one_line_exit_2(tmp_path, command):
    afile = tmp_path / "a-file"
    afile.write_text("x")
    for out, fragment in ((afile, "is a file, not a folder"), ("/proc/lcv-test/x", "cannot write there")):
        code, _, err = cli(*command, "--out", out)
        assert code == 2, err
        assert fragment in err and len(err.strip().splitlines()) == 1
