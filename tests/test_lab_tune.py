"""Tuning on the lab: each evaluation one episode on the robots (here the lab in a box, through
real processes: the world reading the lab's NatNet stream, agents with ROS 2 Twist drivers), a
reset between episodes, failed evaluations kept with their reasons, the e-stop, a killed tune
resumed. The robots of these tests are the paper's lab at a smaller scale (starts 0.4 m from the
centre, 0.25 m/s, 8 s episodes) so that an evaluation takes seconds, not a minute."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lcv import tasks
from lcv.deploy.lab_tune import failure, held_at_the_end
from lcv.tuner.evaluate import Evaluation
from lcv.tuner.space import full_space
from lcv.tuner.tune import read_trials, tune
from tests.helpers import cli, lab_swarm, run_cli, stop_group

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "lab.toml"
BOUNDS = """[bounds]  # around the hand-tuned P: every candidate is a safe one
"P[to_goal,bias]" = [0.12, 0.2]
"P[to_nearest,proximity]" = [-0.04, -0.01]
"""


def small_lab(folder: Path, r0_start: tuple[float, float] | None = None) -> Path:
    """The example inventory at a smaller scale; r0 placed off its start if asked."""
    text = EXAMPLE.read_text()
    text = text.replace(
        'task = "antipodal-lab" ',
        'task = "antipodal-lab"\n[scenario]\nstart_radius_m = 0.4\ngoal_radius_m = 0.25\n'
        "max_speed_mps = 0.25\nsteps = 80\n#",
        1,
    )
    text = text.replace("max_speed_mps = 0.1", "max_speed_mps = 0.25")
    if r0_start is not None:
        text = text.replace('body = "omni1"', f'body = "omni1"\nstart = [{r0_start[0]}, {r0_start[1]}]', 1)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "bounds.toml").write_text(BOUNDS)
    path = folder / "lab.toml"
    path.write_text(text)
    return path


# --- pure logic -----------------------------------------------------------------------------------
def test_a_lab_episode_fails_for_an_estop_a_loss_the_geofence_or_a_bad_pose():
    assert failure({"estops": [], "robots_lost": {}, "safety_interventions": {"r0": {}}, "pose_rejected": {}}) is None
    why = failure(
        {
            "estops": [{"engaged_at_s": 2.0, "reason": "test by me", "released_at_s": None}],
            "robots_lost": {"r1": [[3.5, 35]]},
            "safety_interventions": {"r0": {"geofence: held inside the 1.2 m square": 4, "top speed": 9}},
            "pose_rejected": {"r1": {"frozen": 3}},
        }
    )
    assert why == (
        "e-stop engaged at 2.0 s (test by me), never released; r1 lost at 3.5 s; "
        "r0 held at the geofence x4; r1 pose frozen x3 (motion capture)"
    )
    # a run that ended with the e-stop engaged stops the tune (the next launch would start unlatched)
    released = {"engaged_at_s": 2.0, "reason": "x", "released_at_s": 4.0}
    assert not held_at_the_end({"estops": [released]}) and not held_at_the_end({})
    assert held_at_the_end({"estops": [released, {**released, "released_at_s": None}]})


class Scripted:
    """An evaluator of pure logic for the tune loop: cost = sum(P^2); the evaluations whose
    number is in ``fail`` fail."""

    engine = "lab"
    one_at_a_time = True
    seeds = (0,)

    def __init__(self, fail=()):
        self.fail, self.n = set(fail), 0

    def evaluate(self, Ps):
        out = []
        for P in Ps:
            n, self.n = self.n, self.n + 1
            extra = {"sim_cost": 1.0, "robot_s": 60.0}
            if n in self.fail:
                out.append(
                    Evaluation(float("nan"), 0.0, [], {}, {}, 1.0, failed=f"e-stop in evaluation {n}", extra=extra)
                )
            else:
                c = float(np.sum(np.square(P)))
                out.append(Evaluation(c, 0.0, [c], {}, {}, 1.0, extra=extra))
        return out


def _tune(out: Path, evaluator, calls: int, **kw):
    task = tasks.make("antipodal-lab", {})
    space = full_space(task.preset, -0.1, 0.1)
    return tune(
        task,
        space,
        "bo",
        evaluator,
        out,
        calls=calls,
        initial=2,
        seed=0,
        order="synchronous",
        show_progress=False,
        **kw,
    )


def test_failed_evaluations_are_logged_with_their_reason_and_no_cost(tmp_path):
    summary = _tune(tmp_path, Scripted(fail={1}), calls=3)
    trials = read_trials(tmp_path / "trials.jsonl")
    assert [t["trial"] for t in trials] == [0, 1, 2, 3]
    assert trials[1]["failed"] == "e-stop in evaluation 1" and trials[1]["cost"] is None
    assert all(t["cost"] is not None and "failed" not in t for t in trials[:1] + trials[2:])
    assert summary["evaluations"] == 3 and summary["failed"] == 1
    assert summary["best_cost"] == min(t["cost"] for t in trials if t["cost"] is not None)


def test_a_tune_stops_after_failures_in_a_row_or_when_its_budget_is_spent(tmp_path):
    s = _tune(tmp_path / "a", Scripted(fail={1, 2}), calls=5, max_failures=2)
    assert "2 evaluations in a row failed" in s["stopped"] and s["evaluations"] == 1
    s = _tune(tmp_path / "b", Scripted(), calls=5, budget_s=150.0)  # 60 s of robot time each
    assert "budget of 2.5 min" in s["stopped"] and s["evaluations"] == 3


def test_a_resumed_tune_replays_every_trial_and_numbers_on(tmp_path):
    _tune(tmp_path, Scripted(fail={1}), calls=2)
    summary = _tune(tmp_path, Scripted(), calls=4, resume=True)
    trials = read_trials(tmp_path / "trials.jsonl")
    assert [t["trial"] for t in trials] == [0, 1, 2, 3, 4] and summary["evaluations"] == 4


def test_lab_tune_arguments_are_checked_before_anything_starts(tmp_path):
    code, _, err = cli("tune", "antipodal-lab", "--lab-sim")
    assert code == 2 and "--lab-sim: only a lab tune takes it; give --inventory LAB.toml" in err
    code, _, err = cli("tune", "antipodal-lab", "--inventory", EXAMPLE, "--parallel", "2")
    assert code == 2 and "a lab tune evaluates one P at a time" in err
    code, _, err = cli("tune", "antipodal-lab", "--inventory", EXAMPLE, "--bo-profile", "local")
    assert code == 2 and "a lab tune uses trust" in err
    code, _, err = cli("tune", "antipodal-lab", "--inventory", EXAMPLE, "--warm-start-from", tmp_path)
    assert code == 2 and "not a finished tune" in err
    code, _, err = cli("tune", "antipodal-lab", "--inventory", EXAMPLE, "--bounds", "-1", "1", "--bounds-relative", "1")
    assert code == 2 and "--bounds-relative and --bounds exclude each other" in err


# --- real processes -------------------------------------------------------------------------------
def _start_tune(args: list, log: Path) -> subprocess.Popen:
    with open(log, "wb") as f:
        return subprocess.Popen(
            [sys.executable, "-m", "lcv", "tune", "antipodal-lab", *map(str, args)],
            stdin=subprocess.DEVNULL,
            stdout=f,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )


def _wait_for(path: Path, proc: subprocess.Popen, log: Path, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        assert proc.poll() is None, log.read_text()
        assert time.monotonic() < deadline, f"no {path} after {timeout_s} s: " + log.read_text()[-2000:]
        time.sleep(0.1)


def _lab_positions(out: Path) -> dict:
    return {rid: r["pos"] for rid, r in json.loads((out / "lab" / "lab.json").read_text())["robots"].items()}


def _children_of(out: Path) -> list[int]:
    """Processes whose command line names the tune's folder (its world, agents, lab)."""
    pids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if str(out).encode() in (p / "cmdline").read_bytes():
                    pids.append(int(p.name))
            except OSError:
                pass
    return pids


@pytest.mark.slow
def test_a_lab_tune_through_an_estop_and_a_crash(tmp_path):
    """Two scored evaluations on the lab in a box, r0 placed off its start (the first reset brings
    it home). The e-stop, engaged through ``lcv estop`` during the second evaluation: that trial
    fails with its reason, no robot moves while it is held, and after the release the tune goes on.
    Then the tune is killed during the third and resumed: no evaluation is repeated or lost."""
    inv = small_lab(tmp_path, r0_start=(-0.25, 0.15))
    out, log, swarm = tmp_path / "tune", tmp_path / "tune.log", "labtune-estop"
    proc = _start_tune(
        ["--inventory", inv, "--lab-sim", "--bounds-file", tmp_path / "bounds.toml", "--calls", 2,
         "--initial", 1, "--out", out, "--swarm", swarm],
        log,
    )  # fmt: skip
    try:
        _wait_for(out / "episodes" / "001" / "episode" / "recording.mcap", proc, log, 120)
        time.sleep(1.0)  # the robots are on their way
        engaged_at = time.monotonic()
        r = run_cli("estop", "engage", "--swarm", swarm, "--reason", "test: hands off", timeout=30)
        assert r.returncode == 0, r.stdout + r.stderr
        held_from = time.monotonic() + 0.1
        time.sleep(1.0)  # the bases decelerate (0.5 m/s^2 from 0.25 m/s)
        before = _lab_positions(out)
        time.sleep(2.0)
        after = _lab_positions(out)
        held_to = time.monotonic()
        r = run_cli("estop", "release", "--swarm", swarm, timeout=30)
        assert r.returncode == 0, r.stdout + r.stderr
        _wait_for(out / "episodes" / "002" / "episode" / "recording.mcap", proc, log, 120)
        os.kill(proc.pid, signal.SIGKILL)  # the tune only: its children see it go and stop
        proc.wait(timeout=10)
    finally:
        stop_group(proc, grace_s=20)
    for rid in before:  # nothing moved while the e-stop was held
        assert np.allclose(before[rid], after[rid], atol=1e-4), (rid, before[rid], after[rid])
    sent = [json.loads(line) for line in (out / "lab" / "lab-commands.jsonl").read_text().splitlines()]

    def moves(c: dict) -> bool:
        return any(c["linear"]) or any(c["angular"])

    assert any(moves(c) for c in sent if engaged_at - 1.0 <= c["t"] <= engaged_at)  # driven until then
    # from every robot's confirmation on, zeros (until the tune stops the agents) or nothing at all
    assert not any(moves(c) for c in sent if held_from <= c["t"] <= held_to)
    text = log.read_text()
    assert "FAILED: e-stop engaged" in text and "E-STOP engaged" in text and "e-stop released" in text
    deadline = time.monotonic() + 20
    while _children_of(out) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _children_of(out), "processes of the killed tune are still running"
    before_crash = read_trials(out / "trials.jsonl")
    assert len(before_crash) == 2, text

    r = run_cli("tune", "--resume", out, "--report-mc-trials", 50, timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    trials = read_trials(out / "trials.jsonl")
    assert trials[:2] == before_crash and [t["trial"] for t in trials] == list(range(len(trials)))
    failed = trials[1]  # the second evaluation (episodes/001)
    assert failed["cost"] is None and "e-stop engaged" in failed["failed"] and "test: hands off" in failed["failed"]
    scored = [t for t in trials if not t.get("failed")]
    assert len(scored) == 2 and trials[-1] in scored, r.stderr  # a loaded host may lose a pose: that trial fails too
    assert not any("e-stop" in t["failed"] for t in trials if t.get("failed") and t is not failed)
    assert trials[2]["lab_dir"].endswith("003")  # the killed evaluation (002) was done again
    for t in scored:  # every scored trial: its cost on the lab and in the batch engine
        assert t["cost"] > 0 and t["sim_cost"] > 0
        episode = Path(t["lab_dir"]) / "episode" / "result.json"
        assert json.loads(episode.read_text())["cost"] == t["cost"]
    # the first reset brought r0 home from (-0.25, 0.15) to (-0.4, 0); every reset clear of a touch
    first_reset = json.loads((out / "episodes" / "000" / "reset" / "result.json").read_text())["metrics"]
    assert first_reset["final_goal_error_max_m"] <= 0.05 and first_reset["min_separation_m"] >= 0.16
    report = (out / "report" / "report.txt").read_text()
    assert "sim to real" in report and (out / "report" / "sim_to_real.png").stat().st_size > 5_000


@pytest.mark.slow
def test_an_episode_does_not_start_while_a_robot_is_away_from_its_start(tmp_path):
    from lcv import inventory
    from lcv.deploy import lab

    inv = lab.resolve(inventory.load(small_lab(tmp_path, r0_start=(-0.25, 0.15))), lab_sim=True)
    out = tmp_path / "run"
    swarm = lab_swarm(inv, out, duration_s=5, world_args=("--start-within", "0.05", "--wait", "2"))
    with swarm:
        world = swarm.procs["world"]
        world.wait(timeout=30)
    said = (out / "logs" / "world.log").read_text()
    assert world.returncode != 0, said
    assert "not at the start after 2 s: r0 is 0.21" in said and "m from its start (-0.4, 0), allowed 0.05 m" in said
    assert not (out / "result.json").exists()


def test_the_trust_region_bo_keeps_away_from_a_failed_point_and_resumes_the_same():
    from lcv.tuner.trust import TrustRegionBO

    task = tasks.make("antipodal-lab", {})
    space = full_space(task.preset, -0.1, 0.1)

    def run(fail_at: int, resume_after: int | None = None):
        opt, told = TrustRegionBO(space, seed=3, initial=2), []
        while len(told) < 5:
            for x in opt.ask(opt.batch):
                cost = None if len(told) == fail_at else float(np.sum(np.square(x)))
                opt.tell([x], [cost])
                told.append((x, cost))
            if resume_after is not None and len(told) >= resume_after:  # a resume: a fresh one, told the log
                opt, resume_after = TrustRegionBO(space, seed=3, initial=2), None
                opt.replay([x for x, _ in told], [c for _, c in told])
        return told

    told = run(fail_at=2)
    failed = told[2][0]
    assert told[2][1] is None and not np.allclose(told[3][0], failed)  # not asked again
    best = min((x for x, c in told[:2]), key=lambda x: float(np.sum(np.square(x))))
    assert np.linalg.norm(told[3][0] - best) < np.linalg.norm(told[3][0] - failed)  # nearer the best
    resumed = run(fail_at=2, resume_after=3)
    assert all(np.allclose(a, b) for (a, _), (b, _) in zip(told, resumed))


def test_a_lab_tune_warm_starts_from_the_best_p_of_a_tune_of_its_task(tmp_path):
    from lcv.deploy.tune_cli import warm_start_params
    from lcv.errors import UserError

    sim = tmp_path / "sim"
    code, _, err = cli("tune", "antipodal-lab", "--calls", 2, "--initial", 1, "--out", sim, "--no-report", "--json")
    assert code == 0, err
    assert warm_start_params(sim, tasks.make("antipodal-lab", {})) == str(sim / "best.toml")
    with pytest.raises(UserError, match="a tune of antipodal-lab-v0, not antipodal-v0"):
        warm_start_params(sim, tasks.make("antipodal", {}))


def test_an_estop_between_two_launches_is_latched_and_the_next_launch_starts_stopped(tmp_path):
    """A lab tune holds its swarm's name across launches; between two of them no world runs to hear
    an e-stop. ``lcv estop engage`` then latches it in the swarm's state folder, the next launch's
    world starts with it engaged (no robot moves), and a release over the wire takes it back."""
    from lcv.deploy.local import LocalSwarm
    from lcv.transport import pki
    from lcv.transport.trust import ESTOP_LATCH, claim_swarm, release_swarm, swarm_dir
    from lcv.world.recording import read
    from tests.helpers import quiet

    name, task = "latchgap", tasks.get("antipodal")
    claim = claim_swarm(name)  # as LabEvaluator holds it for a whole tune
    try:
        ids = [f"r{i}" for i in range(task.n_robots)]
        identities = swarm_dir(name) / "pki"
        pki.init(identities, ids)
        r = run_cli("estop", "engage", "--swarm", name, "--reason", "hands on r1")
        assert r.returncode == 0 and "LATCHED" in r.stdout, r.stdout + r.stderr
        out = tmp_path / "run"
        with LocalSwarm(
            task,
            swarm=name,
            realtime=True,
            pki_dir=identities,
            claim=claim,
            world_args=("--duration", "30", "--out", str(out)),
            log_dir=tmp_path / "logs",
            say=quiet,
        ) as swarm:
            time.sleep(1.5)
            r = run_cli("estop", "status", "--swarm", name, "--json")
            status = json.loads(r.stdout)
            assert status["ledger"] == {"engaged": True, "reason": "hands on r1"}, status
            assert status["robots"] == {rid: True for rid in ids}, status
            r = run_cli("estop", "release", "--swarm", name)  # a world runs now: over the wire
            assert r.returncode == 0 and "released" in r.stdout, r.stdout + r.stderr
            deadline = time.monotonic() + 5
            while (swarm_dir(name) / ESTOP_LATCH).exists() and time.monotonic() < deadline:
                time.sleep(0.05)
            assert not (swarm_dir(name) / ESTOP_LATCH).exists()  # the world let go of the latch
            time.sleep(2.0)
            swarm.kill("world", signal.SIGTERM)
            swarm.procs["world"].wait(timeout=30)
        result = json.loads((out / "result.json").read_text())
        (held,) = result["estops"]
        assert held["reason"] == "hands on r1" and held["first_tick"] <= 1 and held["released_at_s"] is not None
        rec = read(out / "recording.mcap")
        before = rec.t <= held["released_at_s"]
        assert before.sum() >= 5 and np.all(rec.pos[before] == rec.pos[0])  # nobody moved while it held
        assert np.max(np.linalg.norm(rec.pos[-1] - rec.pos[0], axis=1)) > 0.05  # and they moved after
        assert (swarm_dir(name) / "pki").is_dir()  # the holder's identities outlive the launch
        r = run_cli("estop", "engage", "--swarm", name)
        assert r.returncode == 0 and (swarm_dir(name) / ESTOP_LATCH).exists()
        r = run_cli("estop", "status", "--swarm", name)
        assert r.returncode == 0 and "between two launches" in r.stdout and "LATCHED (lcv estop engage by" in r.stdout
        r = run_cli("estop", "release", "--swarm", name)
        assert r.returncode == 0 and "released" in r.stdout and not (swarm_dir(name) / ESTOP_LATCH).exists()
    finally:
        release_swarm(name, claim)
    r = run_cli("estop", "engage", "--swarm", name)  # nobody holds the name: nothing to latch it for
    assert r.returncode == 2 and "no swarm of that name is running" in r.stderr, r.stderr
