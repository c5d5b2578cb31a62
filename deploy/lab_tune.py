"""Tuning on the lab (``lcv tune TASK --inventory LAB.toml [--lab-sim]``): each evaluation is one
episode on the robots, between two resets.

An evaluation is two launches of the swarm (the world and one agent per robot on this machine,
mutual TLS with throwaway identities made once for the tune, the swarm's name held on this machine
for the whole tune, so ``lcv estop engage --swarm NAME`` always reaches it: between two launches it
latches the e-stop, and the next launch starts with every robot stopped) against the lab, which
stays up for the whole tune (for ``--lab-sim`` the lab in a box, started once):

1. **the reset**: the task's back leg (every goal is the robot's start) under the reset controller
   (the task's hand-tuned preset: it swaps the robots without a touch; ``--reset-params`` for
   another) and the robots' envelopes, until every robot has been at its start and still for a
   second. A reset that does not bring every robot home, or brings two closer than two radii,
   stops the tune: a person looks at the robots, then ``--resume``.
2. **the episode**: the candidate P; the world starts it only once motion capture says each robot
   is within the goal tolerance of its start and still (``lcv world --start-within``), and it
   ends when the task is done (every robot at its goal and still) or after the task's duration.

The cost is the world's, computed from what motion capture measured. An evaluation fails, with
its reasons and no cost, when the e-stop was engaged, a robot was lost, a robot's envelope held it
at the geofence, or motion capture lost, froze or jumped a pose. While the e-stop is engaged the
swarm stays up (the world holds every robot at zero, the agents are stopped) until it is
released: the tune then resets and goes on. Each trial also has its cost in the batch engine
(``sim_cost``: the same P, synchronous order) for the sim-to-real report.
"""

from __future__ import annotations

import json
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from lcv import tasks
from lcv.config import dumps_controller
from lcv.controller import Controller
from lcv.errors import EpisodeError, UserError
from lcv.inventory import Inventory
from lcv.tasks.base import Task
from lcv.transport import pki
from lcv.transport.trust import claim_swarm, release_swarm, swarm_dir
from lcv.tuner.evaluate import BatchEvaluator, Evaluation

from . import lab
from .local import LocalSwarm, start_serving, stop_groups
from .up import LAB_SETTLE_S

POLL_S = 0.25  # how often a leg asks the world how it goes
START_WAIT_S = 20.0  # the world waits this long for the robots at their starts
RESET_ATTEMPTS = 3  # a reset stopped by the e-stop is done again, at most this often
ESTOP_WAIT_S = 600.0  # how long a leg waits for a release before the tune stops
LEG_MARGIN_S = 30.0  # launch and start, beyond the task's duration, before a leg is given up


def failure(result: dict) -> str | None:
    """Why a lab episode cannot be scored ("; "-joined reasons), from its result.json; None: it can."""
    why = [
        f"e-stop engaged at {e['engaged_at_s']:.1f} s ({e['reason']})"
        + ("" if e.get("released_at_s") is not None else ", never released")
        for e in result.get("estops", [])
    ]
    why += [
        f"{rid} lost at {', '.join(f'{t:g} s' for t, _ in at)}"
        for rid, at in sorted(result.get("robots_lost", {}).items())
    ]
    for rid, reasons in sorted(result.get("safety_interventions", {}).items()):
        why += [f"{rid} held at the geofence x{n}" for reason, n in sorted(reasons.items()) if "geofence" in reason]
    for rid, kinds in sorted(result.get("pose_rejected", {}).items()):
        why += [f"{rid} pose {kind} x{n} (motion capture)" for kind, n in sorted(kinds.items())]
    return "; ".join(why) or None


def held_at_the_end(result: dict) -> bool:
    """Whether a run ended with the e-stop still engaged (its result.json)."""
    return any(e.get("released_at_s") is None for e in result.get("estops", []))


class LabEvaluator:
    """Evaluations on the robots of ``inv`` (see the module docstring); a context manager that
    starts the lab in a box (``lab_sim``) and stops it. ``out``: the tune's folder; each
    evaluation's legs go to ``out/episodes/NNN/{reset,episode}``."""

    engine = "lab"
    one_at_a_time = True  # each evaluation is logged before the next starts

    def __init__(
        self,
        task: Task,
        inv: Inventory,
        base: Controller,
        out: Path,
        lab_sim: bool,
        swarm: str,
        reset_params: str | None = None,
        say=print,
        warm_start_from: str | None = None,
    ):
        lab.check_inventory(inv, task)
        if task.goals is None or not task.fixed_spawn or "leg" not in task.scenario.values:
            raise UserError(f"task {task.id}: a lab tune needs a task with fixed starts and a back leg (antipodal-lab)")
        if task.scenario["leg"] != "out":
            raise UserError("a lab tune evaluates the out leg: leave the scenario's leg at out")
        self.task, self.base, self.out, self.lab_sim, self.say = task, base, out, lab_sim, say
        self.swarm = swarm
        explicit = {k: v for k, v in task.scenario.explicit.items() if k != "leg"}
        self.back = tasks.make(task.id, {**explicit, "leg": "back"})
        #: brings the robots home: the task's hand-tuned preset (it swaps them without a touch)
        self.reset_controller = tasks.load_task_controller(self.back, reset_params)
        # what every process of the tune reads: the lab in a box plays the scenario the tune runs
        self.inv = lab.resolve(replace(inv, scenario=dict(explicit)), lab_sim)
        self.inventory_file = lab.write_resolved(self.inv, out)
        self.endpoint = lab.world_endpoint(self.inv, deployed=False)
        radii = sorted(r.radius_m if r.radius_m is not None else task.robot_radius_m for r in self.inv.robots)
        self.touch_m = radii[-1] + radii[-2] if len(radii) > 1 else 0.0
        self.seeds: tuple[int, ...] = (0,)
        self.sim = BatchEvaluator(task, base, "synchronous", self.seeds)
        self.lab_proc: subprocess.Popen | None = None
        self._claim: int | None = None  # the hold on the swarm's name (claim_swarm), while the tune runs
        self.pki: Path | None = None
        self.episodes = out / "episodes"
        #: what tune.json keeps of this lab tune (a resume rebuilds it from there)
        self.settings = {
            "lab": {
                "inventory": str(Path(inv.source).resolve()),
                "lab_sim": lab_sim,
                "swarm": swarm,
                "reset_params": None if reset_params is None else str(Path(reset_params).resolve()),
                **({"warm_start_from": warm_start_from} if warm_start_from else {}),
            }
        }

    # --- the lab
    def __enter__(self) -> LabEvaluator:
        # the swarm's name held for the whole tune: between two launches ``lcv estop engage``
        # latches the e-stop for the next one, and one set of identities serves every launch
        self._claim = claim_swarm(self.swarm)
        try:
            self.pki = swarm_dir(self.swarm) / "pki"
            pki.init(self.pki, self.inv.ids)
            if self.lab_sim:
                argv = ["lcv.world.lab", "--inventory", str(self.inventory_file), "--out", str(self.out / "lab")]
                self.lab_proc = start_serving(
                    "lab", argv, self.out / "lab.ready", self.out / "logs", deadline=time.monotonic() + 60
                )
                self.say(f"lab in a box up (its log: {self.out / 'logs' / 'lab.log'})")
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc) -> None:
        if self.lab_proc is not None:
            stop_groups([self.lab_proc])
            self.lab_proc = None
        if self._claim is not None:
            release_swarm(self.swarm, self._claim)
            self._claim = None

    # --- evaluations
    def evaluate(self, Ps: np.ndarray) -> list[Evaluation]:
        return [self._evaluate(P) for P in Ps]

    def _evaluate(self, P: np.ndarray) -> Evaluation:
        t0 = time.monotonic()
        here = self._next_folder()
        reset_s = self._reset(here / "reset")
        controller = self.base.with_P(P)
        result = self._leg(self.task, controller, here / "episode", start_within_m=self.task.goal_tolerance_m)
        why = failure(result)
        sim = self.sim.evaluate(P[None])[0]
        robot_s = time.monotonic() - t0
        extra = {
            "sim_cost": sim.cost,
            "lab_dir": str(here),
            "robot_s": round(robot_s, 3),
            "reset_s": round(reset_s, 3),
            "episode_wall_s": result.get("wall_s"),
        }
        if why is not None:
            return Evaluation(float("nan"), 0.0, [], {}, result.get("metrics", {}), robot_s, failed=why, extra=extra)
        cost = float(result["cost"])
        return Evaluation(cost, 0.0, [cost], result["cost_terms"], result["metrics"], robot_s, extra=extra)

    def _next_folder(self) -> Path:
        """A fresh folder for the next evaluation's legs (a resumed tune goes on numbering; the
        legs of an evaluation a crash cut short stay where they are)."""
        self.episodes.mkdir(parents=True, exist_ok=True)
        taken = [int(p.name) for p in self.episodes.iterdir() if p.name.isdigit()]
        here = self.episodes / f"{max(taken, default=-1) + 1:03d}"
        here.mkdir()
        return here

    def _reset(self, out: Path) -> float:
        """Bring every robot back to its start; seconds it took. An EpisodeError when it cannot."""
        t0 = time.monotonic()
        for attempt in range(RESET_ATTEMPTS):
            where = out if attempt == 0 else out.with_name(f"reset-{attempt + 1}")
            result = self._leg(self.back, self.reset_controller, where, start_within_m=None)
            if not result.get("estops"):
                break
            self.say("  the reset was e-stopped: doing it again")
        else:
            raise EpisodeError(f"the reset was e-stopped {RESET_ATTEMPTS} times; see {out.parent}")
        m = result.get("metrics", {})
        err, sep, tol = m.get("final_goal_error_max_m"), m.get("min_separation_m"), self.task.goal_tolerance_m
        if err is None or err > tol:
            off = "no robot pose" if err is None else f"a robot {err:.3f} m from its start (tolerance {tol:g} m)"
            raise EpisodeError(
                f"the reset left {off}: place the robots at their starts by hand, then --resume "
                f"(the reset's run: {where})"
            )
        if sep is not None and sep < self.touch_m:
            raise EpisodeError(
                f"the reset brought two robots within {sep:.3f} m of each other (two radii {self.touch_m:.3f} m): "
                f"the tune stops; check the robots and the reset controller (its run: {where})"
            )
        return time.monotonic() - t0

    def _leg(self, task: Task, controller: Controller, out: Path, start_within_m: float | None) -> dict:
        """One real-time run of ``task`` under ``controller`` on the lab; its result.json."""
        out.mkdir(parents=True, exist_ok=True)
        params = out / "params.toml"
        params.write_text(dumps_controller(controller, meta={"task": task.id, "leg": task.scenario["leg"]}))
        world_args = [
            "--inventory",
            str(self.inventory_file),
            "--out",
            str(out),
            "--until-done",
            str(LAB_SETTLE_S),
            "--wait",
            str(START_WAIT_S),
        ]
        if start_within_m is not None:
            world_args += ["--start-within", str(start_within_m)]
        swarm = LocalSwarm(
            task,
            swarm=self.swarm,
            ids=self.inv.ids,
            params=str(params),
            realtime=True,
            world_args=tuple(world_args),
            agent_args=("--inventory", str(self.inventory_file)),
            log_dir=out / "logs",
            endpoint=self.endpoint,
            say=lambda *a, **k: None,
            pki_dir=self.pki,
            claim=self._claim,
        )
        with swarm:
            self._watch(swarm, task.steps * task.dt_s)
        path = out / "result.json"
        if not path.exists():
            raise EpisodeError(f"{out}: the world ended without a result: {world_said(out / 'logs' / 'world.log')}")
        result = json.loads(path.read_text())
        if held_at_the_end(result):  # the next launch would start unlatched: nothing moves again without a person
            raise EpisodeError(
                f"the e-stop was still engaged when the run in {out} ended: the tune stops; once the robots "
                f"are safe, lcv tune --resume {self.out} goes on"
            )
        return result

    def _watch(self, swarm: LocalSwarm, duration_s: float) -> None:
        """Until the world ends the run (done), or the task's duration has passed; while the e-stop
        is engaged, the agents are stopped and the world held up until the release."""
        import signal

        from .status import world_status

        world = swarm.procs["world"]
        deadline = time.monotonic() + duration_s + LEG_MARGIN_S
        engaged_at: float | None = None
        while world.poll() is None:
            time.sleep(POLL_S)
            st = world_status(swarm.client, swarm.keys)
            if st is not None and st.estop and engaged_at is None:
                engaged_at = time.monotonic()
                self.say(
                    "  E-STOP engaged: this evaluation fails; release it to go on "
                    f"(lcv estop release --swarm {swarm.swarm})"
                )
                stop_groups([p for rid, p in swarm.procs.items() if rid in swarm.ids])  # no command after the release
            elif st is not None and not st.estop and engaged_at is not None:
                self.say(f"  e-stop released after {time.monotonic() - engaged_at:.1f} s")
                break
            elif engaged_at is not None and time.monotonic() - engaged_at > ESTOP_WAIT_S:
                break  # the result says it was never released: the tune stops
            elif engaged_at is None and (
                time.monotonic() > deadline or (st is not None and st.elapsed_s >= duration_s)
            ):
                break
        if world.poll() is None:
            swarm.kill("world", signal.SIGTERM)  # it writes its result on the way out
            try:
                world.wait(timeout=15)
            except Exception:  # noqa: BLE001 - stop() kills it; the missing result says so
                pass


def world_said(log: Path) -> str:
    """A world's last word: the one line an lcv process prints when it fails."""
    try:
        lines = log.read_text(errors="replace").splitlines()
    except OSError:
        return f"no log at {log}"
    said = [line.split(": ", 1)[1] for line in lines if line.startswith(("lcv: ", "lcv world: "))]
    return said[-1] if said else (lines[-1] if lines else "nothing in its log")


def check_lab_args(args) -> None:
    """Refuse what a lab tune cannot do, before anything starts."""
    if getattr(args, "parallel", 1) > 1:
        raise UserError("--parallel: a lab has one set of robots; a lab tune evaluates one P at a time")
    if getattr(args, "engine", "batch") != "batch":
        raise UserError("--engine: a lab tune runs its episodes on the lab (leave --engine out)")
    if getattr(args, "episodes", 1) != 1:
        raise UserError("--episodes: a lab episode starts where the robots stand; one per evaluation")
