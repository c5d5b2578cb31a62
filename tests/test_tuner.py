"""The tuner: ask/tell optimizers, durable resumable trial logs, reports, bad input."""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from lcv import tasks
from lcv.tuner.evaluate import BatchEvaluator, DistributedEvaluator
from lcv.tuner.space import full_space, space_from_file
from lcv.tuner.tune import read_trials
from tests.helpers import quiet, run_cli


@pytest.mark.slow
def test_tune_json_and_best_params_reproduce_with_lcv_run(tmp_path):
    out = tmp_path / "t"
    r = run_cli(
        "tune",
        "antipodal",
        "--calls",
        14,
        "--initial",
        6,
        "--bounds",
        -0.8,
        0.8,
        "--seed",
        3,
        "--out",
        out,
        "--json",
        "--report-mc-trials",
        200,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["evaluations"] == 14 and s["task"] == "antipodal-v0"
    trials = read_trials(out / "trials.jsonl")
    assert len(trials) == 14 and s["best_cost"] == min(t["cost"] for t in trials)
    for t in trials:
        assert set(t["x"]) == {
            f"P[{v},{c}]"
            for v in ("to_goal", "to_goal_perp", "to_nearest", "to_nearest_perp")
            for c in ("goal_distance", "proximity", "bias")
        }
        assert all(-0.8 <= v <= 0.8 for v in t["x"].values())
    again = run_cli("run", "antipodal", "--params", s["best_params"], "--json", "--out", tmp_path / "run")
    assert json.loads(again.stdout)["cost"] == pytest.approx(s["best_cost"], rel=1e-12)
    for pic in s["report"].values():
        assert os.path.getsize(pic) > 10_000


def test_the_suggested_run_of_a_tune_is_the_scenario_it_was_tuned_for(tmp_path):
    fenced = ("--set", "geofence=true", "--set", "arena_m=6")  # the batch engine holds the robots in
    r = run_cli(
        "tune", "antipodal", *fenced, "--optimizer", "random", "--calls", 6, "--no-report", "--out", tmp_path / "t"
    )
    assert r.returncode == 0, r.stderr
    best = json.loads((tmp_path / "t" / "summary.json").read_text())["best_cost"]
    suggested = shlex.split(r.stdout.rsplit("(", 1)[1].rstrip().rstrip(")"))
    assert suggested[:2] == ["lcv", "run"] and "geofence=true" in suggested
    again = json.loads(run_cli(*suggested[1:], "--json", "--out", tmp_path / "run").stdout)
    assert again["cost"] == best and sum(again["geofence_held"]) > 0


@pytest.mark.parametrize("optimizer", ["random", "cmaes", "bo"])
def test_every_optimizer_spends_the_budget_inside_the_bounds(optimizer, tmp_path):
    from lcv.tuner.tune import tune

    T = tasks.get("antipodal")
    space = full_space(T.preset, -0.5, 0.5)
    s = tune(
        T,
        space,
        optimizer,
        BatchEvaluator(T, T.preset, "sequential", [0]),
        tmp_path,
        calls=17,
        initial=5,
        seed=1,
        order="sequential",
        show_progress=False,
    )
    trials = read_trials(tmp_path / "trials.jsonl")
    assert s["evaluations"] == len(trials) == 17
    xs = np.array([[t["x"][n] for n in space.names] for t in trials])
    assert (xs >= -0.5).all() and (xs <= 0.5).all()
    assert len({tuple(x) for x in xs}) == 17  # no point evaluated twice


@pytest.mark.slow
def test_a_killed_tune_resumes_with_every_evaluation_exactly_once(tmp_path):
    out = tmp_path / "t"
    cmd = [
        sys.executable,
        "-m",
        "lcv",
        "tune",
        "antipodal",
        "--calls",
        40,
        "--initial",
        5,
        "--seed",
        2,
        "--out",
        out,
        "--json",
        "--no-report",
    ]
    proc = subprocess.Popen(
        list(map(str, cmd)), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if len(read_trials(out / "trials.jsonl")) >= 15:
                break
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    before = read_trials(out / "trials.jsonl")
    assert 15 <= len(before) < 40, "the tune finished before it could be killed"
    r = run_cli("tune", "--resume", out, "--json", "--no-report", timeout=300)
    assert r.returncode == 0, r.stderr
    after = read_trials(out / "trials.jsonl")
    assert [t["trial"] for t in after] == list(range(40))
    assert after[: len(before)] == before  # nothing rewritten
    xs = {tuple(t["x"].values()) for t in after}
    assert len(xs) == 40  # no evaluation repeated
    assert json.loads(r.stdout)["evaluations"] == 40


def test_torn_last_line_is_ignored_on_resume(tmp_path):
    from lcv.tuner.tune import tune

    T = tasks.get("antipodal")
    space = full_space(T.preset, -1, 1)
    ev = BatchEvaluator(T, T.preset, "sequential", [0])
    tune(T, space, "random", ev, tmp_path, calls=5, initial=1, seed=0, order="sequential", show_progress=False)
    with open(tmp_path / "trials.jsonl", "a") as f:
        f.write('{"trial": 5, "x": {"P[to_go')  # killed mid-write
    assert len(read_trials(tmp_path / "trials.jsonl")) == 5


@pytest.mark.slow
def test_distributed_evaluation_keeps_the_processes_up_and_matches_batch(tmp_path):
    from lcv.deploy.local import LocalSwarm

    T = tasks.get("antipodal")
    rng = np.random.default_rng(5)
    Ps = np.stack(
        [
            T.preset.P_array,
            T.preset.P_array + rng.normal(0, 0.05, T.preset.shape),
            rng.uniform(-0.5, 0.5, T.preset.shape),
        ]
    )
    batch = BatchEvaluator(T, T.preset, "sequential", [0]).evaluate(Ps)
    with LocalSwarm(T, say=quiet, log_dir=tmp_path / "logs") as swarm:
        pids = {n: p.pid for n, p in swarm.procs.items()}
        dist = DistributedEvaluator(swarm, T.preset, "sequential", [0]).evaluate(Ps)
        assert {n: p.pid for n, p in swarm.procs.items()} == pids
        assert all(p.poll() is None for p in swarm.procs.values())
    for b, d in zip(batch, dist):
        assert d.cost == pytest.approx(b.cost, abs=1e-6)


def test_bounds_file_tunes_only_the_listed_entries(tmp_path):
    T = tasks.get("antipodal")
    f = tmp_path / "b.toml"
    f.write_text('[bounds]\n"P[to_goal,bias]" = [0.0, 1.5]\n"P[to_nearest_perp,proximity]" = [-1, 1]\n')
    space = space_from_file(T.preset, f)
    assert space.names == ("P[to_goal,bias]", "P[to_nearest_perp,proximity]")
    P = space.to_P([1.2, -0.3])
    expected = T.preset.P_array.copy()
    expected[0, 2], expected[3, 1] = 1.2, -0.3
    assert np.array_equal(P, expected)
    f.write_text('[bounds]\n"P[to_gaol,bias]" = [0.0, 1.5]\n')
    with pytest.raises(Exception, match="did you mean 'P\\[to_goal,bias\\]'"):
        space_from_file(T.preset, f)


@pytest.mark.parametrize(
    "args, fragment",
    [
        (("antipodal", "--bounds", 1, -1), "low (1) must be below high (-1)"),
        (("antipodal", "--bounds", 0.5, 0.5), "must be below"),
        (("antipodal", "--calls", 5, "--initial", 10), "below the initial design"),
        (("antipodal", "--optimizer", "cmaess"), "unknown optimizer 'cmaess' (did you mean 'cmaes'?)"),
        (("flocking",), "has no cost"),
        (("antipodal", "--episodes", 3), "fixed spawn"),
    ],
)
def test_bad_tune_arguments_are_one_line_exit_2(args, fragment, tmp_path):
    r = run_cli("tune", *args, "--out", tmp_path / "t")
    assert r.returncode == 2, r.stderr
    assert fragment in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_experiment_with_no_seeds_is_one_line_exit_2(tmp_path):
    r = run_cli("experiment", "antipodal", "--seeds", 0, "--out", tmp_path / "e")
    assert r.returncode == 2, r.stderr
    assert "--seeds 0: must be at least 1" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "e" / "experiment.json").exists()


def test_report_over_several_tunes(tmp_path):
    from lcv.tuner.report import report
    from lcv.tuner.tune import tune

    T = tasks.get("antipodal")
    space = full_space(T.preset, -1, 1)
    ev = BatchEvaluator(T, T.preset, "sequential", [0])
    for opt in ("random", "cmaes"):
        tune(T, space, opt, ev, tmp_path / opt, calls=12, initial=3, seed=0, order="sequential", show_progress=False)
    rep = report([tmp_path / "random", tmp_path / "cmaes"], tmp_path / "rep", mc_trials=300)
    assert len(rep["runs"]) == 2 and rep["montecarlo"]["trials"] == 300
    assert rep["best_cost"] == min(r["best_cost"] for r in rep["runs"])
    assert all(os.path.getsize(p) > 10_000 for p in rep["pictures"].values())


@pytest.mark.slow
def test_cli_tune_with_the_distributed_engine(tmp_path):
    out = tmp_path / "t"
    r = run_cli(
        "tune",
        "antipodal",
        "--engine",
        "distributed",
        "--optimizer",
        "random",
        "--calls",
        3,
        "--out",
        out,
        "--json",
        "--no-report",
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["engine"] == "distributed" and s["evaluations"] == 3
    trials = read_trials(out / "trials.jsonl")
    T = tasks.get("antipodal")
    batch = BatchEvaluator(T, T.preset, "sequential", [0]).evaluate(np.array([t["P"] for t in trials]))
    for t, b in zip(trials, batch):  # bitwise: a tune takes the same path on either engine
        assert t["engine"] == "distributed" and t["cost"] == b.cost, (t["cost"], b.cost)


@pytest.mark.slow
def test_foraging_bo_beats_the_hand_tuned_P_on_held_out_spawns(tmp_path):
    """The authors' BO scored each candidate on one random spawn and did not beat the hand-tuned P;
    scored on 5 fixed spawns (common random numbers) and warm-started, it does on 20 fresh ones."""
    from lcv.config import load_controller
    from lcv.tuner.experiments import FORAGING_BOUNDS
    from lcv.tuner.report import held_out
    from lcv.tuner.tune import tune

    T = tasks.get("foraging")
    space = space_from_file(T.preset, FORAGING_BOUNDS)
    assert space.dims == 20
    ev = BatchEvaluator(T, T.preset, "sequential", range(5))
    tune(
        T,
        space,
        "bo",
        ev,
        tmp_path,
        calls=60,
        initial=10,
        seed=0,
        order="sequential",
        show_progress=False,
        warm_start=True,
    )
    tuned = load_controller(tmp_path / "best.toml", base=T.preset)
    fresh = list(range(1000, 1020))
    cmp = held_out(T, {"hand": T.preset, "tuned": tuned}, fresh, "sequential")
    assert cmp["tuned"]["mean"] < cmp["hand"]["mean"], cmp


def test_warm_started_bo_improves_on_the_hand_tuned_antipodal_P_within_the_authors_budget(tmp_path):
    """30 evaluations in [-0.8, 0.8], started from the hand-tuned P (265.381): BO with the local
    candidates, then refinement from evaluation 18, finds a cheaper P (seeds 0-19 all do; seed 0:
    248.8)."""
    from lcv.tuner.tune import tune

    T = tasks.get("antipodal")
    ev = BatchEvaluator(T, T.preset, "sequential", [0])
    s = tune(
        T,
        full_space(T.preset, -0.8, 0.8),
        "bo",
        ev,
        tmp_path,
        calls=30,
        initial=10,
        seed=0,
        order="sequential",
        show_progress=False,
        warm_start=True,
    )
    trials = read_trials(tmp_path / "trials.jsonl")
    assert trials[0]["P"] == T.preset.P_array.tolist() and trials[0]["cost"] == pytest.approx(265.381, abs=5e-4)
    assert len(trials) == 30 and s["best_cost"] < 255.0, s["best_cost"]


def _bowl_space(d: int):
    from lcv.tuner.space import Space

    return Space(
        base=tasks.get("antipodal").preset,
        names=tuple(f"x{i}" for i in range(d)),
        low=np.full(d, -1.0),
        high=np.full(d, 1.0),
        index=np.array([(i // 3, i % 3) for i in range(d)]),
    )


@pytest.mark.slow
def test_local_candidates_refine_where_uniform_sampling_does_not():
    """On a 6-d bowl (minimum 1), EI over uniform points (the "lean" profile) keeps exploring
    (1.02-1.06 after 40 calls, seeds 0-2); with perturbations of the best points ("local") BO
    homes in (1.002-1.006). Pure optimizer logic, no episodes."""
    from lcv.tuner.optimizers import BayesOpt

    d = 6
    centre = np.linspace(-0.5, 0.5, d)
    space = _bowl_space(d)

    def best_after(profile, seed, calls=40):
        opt, best = BayesOpt(space, seed, initial=10, profile=profile), np.inf
        for _ in range(calls):
            x = opt.ask(1)
            y = float(np.sum((x[0] - centre) ** 2)) + 1.0
            opt.tell(x, [y])
            best = min(best, y)
        return best

    local = [best_after("local", s) for s in range(3)]
    lean = [best_after("lean", s) for s in range(3)]
    assert max(local) < min(lean), (local, lean)


@pytest.mark.parametrize("calls", [None, 14])
def test_a_resumed_bo_asks_the_points_the_uninterrupted_one_would_have(calls):
    """After the initial design, BO's next point depends only on the points told (replayed from
    trials.jsonl on --resume), not on how many asks the process made before; so does the
    refinement's step (calls=14: refining from point 8 on). Pure logic."""
    from lcv.tuner.optimizers import BayesOpt

    space = _bowl_space(4)

    def f(x):
        return float(np.sum((x - 0.3) ** 2)) + 1.0

    whole, xs, ys = BayesOpt(space, 3, initial=5, calls=calls), [], []
    for _ in range(14):
        x = whole.ask(1)
        xs += x
        ys += [f(x[0])]
        whole.tell(x, ys[-1:])
    resumed = BayesOpt(space, 3, initial=5, calls=calls)
    resumed.replay(xs[:9], ys[:9])
    for i in range(9, 14):
        x = resumed.ask(1)
        np.testing.assert_array_equal(x[0], xs[i])
        resumed.tell(x, [f(x[0])])


def test_late_in_the_budget_bo_refines_the_best_point():
    """From 60 % of the budget on, once the best point is no worse than the base controller, BO
    asks small Gaussian steps from the best point (first 0.005 of the width, then by the 1/5
    success rule) and stops fitting the GP; while no point is that good it keeps using the GP.
    Pure logic."""
    from lcv.tuner.optimizers import REFINE_STEP0, BayesOpt

    space = _bowl_space(6)
    width = space.high - space.low

    def f(x):
        return float(np.sum((x - 0.2) ** 2)) + 1.0

    def run(reference_cost):
        """The optimizer after 20 points, and how far its 13th ask lay from the best point."""
        opt = BayesOpt(space, 0, initial=5, calls=20, reference_cost=reference_cost)
        for i in range(20):
            x = opt.ask(1)[0]
            if i == 12:
                move = np.abs(x - np.array(opt.opt.Xi[int(np.argmin(opt.opt.yi))])).max() / width.max()
            opt.tell([x], [f(x)])
        return opt, move

    opt, move = run(reference_cost=None)
    assert opt.refine_after == 12
    assert len(opt.opt.models) == 7  # fitted after points 5..11, not after
    assert move < 5 * REFINE_STEP0, move  # one step of 0.005 per coordinate, not a GP proposal
    never, _ = run(reference_cost=0.999)  # the bowl's minimum is 1: no point is that good
    assert len(never.opt.models) == 16  # the GP is fitted after every point from the 5th


class CountingEvaluator(BatchEvaluator):
    """The batch evaluator, remembering every P it was asked to score."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.scored: list[np.ndarray] = []

    def evaluate(self, Ps):
        self.scored += [np.array(P) for P in Ps]
        return super().evaluate(Ps)


@pytest.mark.parametrize("profile", ["auto", "local"])
def test_a_cold_tune_evaluates_only_what_its_optimizer_proposes(profile, tmp_path):
    from lcv.tuner.tune import tune

    T = tasks.get("antipodal")
    hand = T.preset.P_array
    for warm in (False, True):
        ev = CountingEvaluator(T, T.preset, "sequential", [0])
        out = tmp_path / f"{profile}-{warm}"
        s = tune(
            T,
            full_space(T.preset, -0.8, 0.8),
            "bo",
            ev,
            out,
            calls=12,
            initial=5,
            seed=0,
            order="sequential",
            bo_profile=profile,
            show_progress=False,
            warm_start=warm,
        )
        trials = read_trials(out / "trials.jsonl")
        hand_scored = sum(np.array_equal(P, hand) for P in ev.scored)
        if warm:  # the hand-tuned P is trial 0 (and scikit-optimize's profiles score it once more for their cap)
            assert np.array_equal(trials[0]["P"], hand) and hand_scored == 2  # warm: "auto" is "local"
        else:
            assert hand_scored == 0 and len(ev.scored) == 12 == s["evaluations"], (profile, len(ev.scored))
        assert json.loads((out / "tune.json").read_text())["bo_profile"] == (
            "trust" if profile == "auto" and not warm else "local"
        )


def test_the_trust_region_bo_resumes_asks_batches_and_restarts_by_the_costs_told():
    """TuRBO's state is a function of the costs told, in rounds: a resumed tune asks what the
    uninterrupted one would have; q points per round are distinct; failing rounds halve the
    region and an exhausted region samples the whole box once, then starts again. Pure logic."""
    from lcv.tuner import trust

    space = _bowl_space(4)

    def f(x):
        return float(np.sum((x - 0.3) ** 2)) + 1.0

    for q in (1, 3):
        whole, xs, ys = trust.TrustRegionBO(space, 3, initial=5, q=q), [], []
        while len(ys) < 14:
            batch = whole.ask(whole.batch)
            assert len({tuple(x) for x in batch}) == len(batch) and all(space.contains(x) for x in batch)
            xs += batch
            ys += [f(x) for x in batch]
            whole.tell(batch, ys[-len(batch) :])
        resumed = trust.TrustRegionBO(space, 3, initial=5, q=q)
        resumed.replay(xs[:11], ys[:11])  # 5 design points, then rounds of q: 11 ends a round for q = 1 and 3
        np.testing.assert_array_equal(resumed.ask(q), xs[11 : 11 + q])
    opt = trust.TrustRegionBO(space, 0, initial=2, q=1)
    opt.tell([space.low, space.high], [5.0, 6.0])
    assert opt.region() == trust.LENGTH_INIT
    for k in range(1, 40):  # rounds that never improve on 5.0
        opt.tell([space.low], [7.0])
        halvings = k // trust.FAILURE_TOL
        expected = trust.LENGTH_INIT / 2**halvings
        if expected < trust.LENGTH_MIN:
            break
        assert opt.region() == pytest.approx(expected), k
    assert opt.region() == trust.RESTART_LENGTH  # exhausted: one round over the whole box
    opt.tell([space.low], [7.0])
    assert opt.region() == trust.LENGTH_INIT  # then a fresh region around the best


@pytest.mark.slow
def test_parallel_tunes_propose_k_points_a_round_and_resume_with_them(tmp_path):
    out = tmp_path / "p"
    r = run_cli(
        "tune",
        "antipodal",
        "--calls",
        16,
        "--initial",
        6,
        "--parallel",
        2,
        "--bounds",
        -0.8,
        0.8,
        "--out",
        out,
        "--json",
        "--no-report",
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    conf = json.loads((out / "tune.json").read_text())
    assert conf["parallel"] == 2 and conf["bo_profile"] == "trust"
    trials = read_trials(out / "trials.jsonl")
    assert len(trials) == 16 and len({tuple(t["x"].values()) for t in trials}) == 16
    # trials after the design come in pairs scored in one batch run: the same eval_s each
    pairs = [trials[i : i + 2] for i in range(6, 16, 2)]
    assert all(a["eval_s"] == b["eval_s"] for a, b in pairs)
    r = run_cli("tune", "--resume", out, "--calls", 20, "--json", "--no-report", timeout=300)
    assert r.returncode == 0, r.stderr
    assert len(read_trials(out / "trials.jsonl")) == 20
    bad = run_cli("tune", "antipodal", "--parallel", 2, "--bo-profile", "local", "--out", tmp_path / "b")
    assert bad.returncode == 2 and "--parallel 2: BO profile local proposes one point at a time" in bad.stderr
