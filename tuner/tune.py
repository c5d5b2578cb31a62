"""A tune: ask, evaluate, log, tell, until the budget is spent; resumable from its trial log.

Files in the output folder:

- ``tune.json``: the settings (task, optimizer, bounds, seeds, engine, order, budget); a resume
  checks them, so a resumed tune is the same tune.
- ``trials.jsonl``: one JSON line per evaluation, appended and fsync'ed *before* the optimizer is
  told, so a killed tune loses at most the evaluations in flight and never repeats one.
- ``best.toml``: the best controller so far, a params file ``lcv run`` / ``lcv up`` accept as is.
- ``summary.json``: best cost, timing split (optimizer vs episodes), where things are.

A warm-started BO also scores the base controller once (not a trial): its cost sets the GP's
cost cap. A cold tune evaluates only what its optimizer proposes; its cap comes from its own costs.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lcv.config import controller_to_dict, dumps_controller
from lcv.errors import EpisodeError, UserError
from lcv.files import json_text, write_json, write_text_atomic
from lcv.tasks.base import Task

from . import optimizers
from .evaluate import Evaluator
from .space import Space

TRIALS = "trials.jsonl"


@dataclass
class TuneState:
    trials: list[dict] = field(default_factory=list)  # every trial, failed ones included
    optimizer_s: float = 0.0
    episode_s: float = 0.0

    @property
    def scored(self) -> list[dict]:
        """The trials with a cost (a failed one has its reason instead)."""
        return [t for t in self.trials if not t.get("failed")]

    @property
    def best(self) -> dict:
        """The best trial so far (a ValueError before the first with a cost)."""
        if not self.scored:
            raise ValueError("no trial with a cost yet")
        return min(self.scored, key=lambda t: t["cost"])

    @property
    def failures_in_a_row(self) -> int:
        n = 0
        for t in reversed(self.trials):
            if not t.get("failed"):
                break
            n += 1
        return n

    @property
    def spent_s(self) -> float:
        """What the evaluations took [s] (a lab's: robot time, resets included)."""
        return sum(t.get("robot_s", t["eval_s"]) for t in self.trials)


def read_trials(path: Path) -> list[dict]:
    """Trials from a log; a torn last line (killed mid-write) is ignored, any other bad line is
    an error naming the line."""
    if not path.exists():
        return []
    lines = path.read_text(encoding="utf-8").splitlines()
    out = []
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines):
                break
            raise UserError(f"{path}:{i}: not a JSON line; the trial log is damaged") from None
    return out


def heal_trials(path: Path) -> str | None:
    """Set aside a torn last line (a tune killed while writing it): it is appended to
    ``<log>.torn`` (never deleted) and the log is cut back to its last whole line, so that the
    evaluation is done again. Returns the torn text, or None if the log was whole."""
    if not path.exists():
        return None
    data = path.read_bytes()
    cut = data.rfind(b"\n") + 1
    tail = data[cut:]
    if not tail:
        return None
    with open(path.with_name(path.name + ".torn"), "ab") as f:
        f.write(tail + b"\n")
        f.flush()
        os.fsync(f.fileno())
    write_text_atomic(path, data[:cut].decode("utf-8", "replace"))
    return tail.decode("utf-8", "replace")


def _append(path: Path, record: dict) -> None:
    with open(path, "a", encoding="utf-8") as f:
        f.write(json_text(record) + "\n")
        f.flush()
        os.fsync(f.fileno())


def progress_bar(done: int, total: int, best: float | None, elapsed: float) -> None:
    """A bar redrawn in place on a terminal; into a log file or pipe, one line per tenth of the
    budget (so progress does not pile up as one long line of carriage returns)."""
    width = 30
    fill = int(width * done / max(total, 1))
    best_s = "-" if best is None else f"{best:.3f}"
    line = f"[{'#' * fill}{'.' * (width - fill)}] {done}/{total}  best {best_s}  {elapsed:.1f} s"
    if sys.stderr.isatty():
        sys.stderr.write("\r" + line + ("\n" if done >= total else ""))
    elif done >= total or done % max(1, total // 10) == 0:
        sys.stderr.write(line + "\n")
    sys.stderr.flush()


def settings(
    task: Task,
    space: Space,
    optimizer: str,
    evaluator: Evaluator,
    order: str,
    calls: int,
    initial: int,
    seed: int,
    bo_profile: str,
    warm_start: bool,
    parallel: int = 1,
) -> dict:
    return {
        **({"parallel": parallel} if parallel > 1 else {}),
        "task": task.id,
        "optimizer": optimizer,
        "bo_profile": bo_profile,
        "warm_start": warm_start,
        "engine": evaluator.engine,
        "order": order,
        "calls": calls,
        "initial": initial,
        "seed": seed,
        "episode_seeds": list(evaluator.seeds),
        "base_controller": controller_to_dict(space.base),
        "dimensions": {n: [float(lo), float(hi)] for n, lo, hi in zip(space.names, space.low, space.high)},
        **({"scenario": dict(task.scenario.explicit)} if task.scenario.explicit else {}),
        **getattr(evaluator, "settings", {}),  # a lab tune's inventory and swarm
    }


def tune(
    task: Task,
    space: Space,
    optimizer: str,
    evaluator: Evaluator,
    out: Path,
    calls: int,
    initial: int,
    seed: int,
    order: str,
    bo_profile: str = optimizers.AUTO,
    resume: bool = False,
    show_progress: bool = True,
    warm_start: bool = False,
    parallel: int = 1,
    budget_s: float | None = None,
    max_failures: int = 3,
) -> dict:
    """Run (or resume) a tune; returns the summary dict (also written to summary.json).
    ``parallel``: points proposed per round after the initial design, evaluated together.
    ``calls`` counts evaluations with a cost; a failed one (its reasons logged) is told to an
    optimizer that ``takes_failures`` as cost None (the trust-region BO keeps away from it), to
    the others not at all. The tune stops early after ``max_failures`` failures in a row or once the
    evaluations have taken ``budget_s`` [s]."""
    if task.cost is None:
        raise UserError(f"task '{task.id}' has no cost to tune")
    optimizers.check_budget(optimizer, calls, initial)
    if parallel < 1:
        raise UserError(f"--parallel must be at least 1, got {parallel}")
    bo_profile = optimizers.bo_profile_for(bo_profile, warm_start)
    out.mkdir(parents=True, exist_ok=True)
    conf = settings(task, space, optimizer, evaluator, order, calls, initial, seed, bo_profile, warm_start, parallel)
    conf_path, trials_path = out / "tune.json", out / TRIALS
    if resume:
        if not conf_path.exists():
            raise UserError(f"{out}: nothing to resume (no tune.json)")
        old = json.loads(conf_path.read_text())
        diff = [k for k in conf if k != "calls" and old.get(k) != conf[k]]
        if diff:
            raise UserError(f"{out}: --resume with other settings ({', '.join(diff)}) than the tune there")
        torn = heal_trials(trials_path)
        if torn is not None:
            print(
                f"{trials_path}: its last line was torn ({len(torn)} characters, kept in "
                f"{trials_path.name}.torn); that evaluation is done again",
                file=sys.stderr,
            )
    elif trials_path.exists() and read_trials(trials_path):
        raise UserError(f"{out} already holds a tune: use --resume, or another --out")
    write_json(conf_path, conf)

    state = TuneState(trials=read_trials(trials_path))
    t = time.perf_counter()
    warm_bo = optimizer == "bo" and warm_start and bo_profile != "trust"
    reference = evaluator.evaluate(space.base.P_array[None])[0].cost if warm_bo else None
    state.episode_s += time.perf_counter() - t
    opt = optimizers.make(
        optimizer,
        space,
        seed,
        initial,
        bo_profile,
        x0=space.from_P(space.base.P) if warm_start else None,
        reference_cost=reference,
        calls=calls,
        parallel=parallel,
    )
    t0 = time.perf_counter()
    failures = getattr(opt, "takes_failures", False)  # told as cost None; other optimizers never hear of them
    told = state.trials if failures else state.scored
    if told:
        opt.replay([np.array([t["x"][n] for n in space.names]) for t in told], [t["cost"] for t in told])
        state.optimizer_s += time.perf_counter() - t0
    one_at_a_time = getattr(evaluator, "one_at_a_time", False)
    wall0 = time.perf_counter()
    stopped = None
    while len(state.scored) < calls and stopped is None:
        n = min(opt.batch, calls - len(state.scored))
        t = time.perf_counter()
        xs = opt.ask(n)
        state.optimizer_s += time.perf_counter() - t
        evals = []
        for chunk in [[x] for x in xs] if one_at_a_time else [xs]:  # one at a time: each logged at once
            t = time.perf_counter()
            done = evaluator.evaluate(space.to_Ps(chunk))
            state.episode_s += time.perf_counter() - t
            for x, ev in zip(chunk, done):
                record = _record(len(state.trials), space, x, ev, evaluator, order, optimizer)
                _append(trials_path, record)  # durable before the optimizer hears of it
                state.trials.append(record)
                if one_at_a_time and show_progress:
                    print(trial_line(record, state, calls), file=sys.stderr, flush=True)
            evals += done
            stopped = _stop_reason(state, budget_s, max_failures)
            if stopped is not None:
                break
        outcomes = [(x, None if ev.failed else ev.cost) for x, ev in zip(xs, evals) if failures or not ev.failed]
        t = time.perf_counter()
        if outcomes:
            opt.tell([x for x, _ in outcomes], [c for _, c in outcomes])
        state.optimizer_s += time.perf_counter() - t
        if show_progress and not one_at_a_time:
            progress_bar(
                len(state.scored), calls, state.best["cost"] if state.scored else None, time.perf_counter() - wall0
            )
    if stopped is not None and show_progress:
        print(f"the tune stops: {stopped} (lcv tune --resume {out} goes on)", file=sys.stderr)
    if not state.scored:
        raise EpisodeError(f"no evaluation could be scored ({stopped or 'every one failed'}); see {trials_path}")
    return finish(task, space, out, state, conf, stopped)


def _record(index: int, space: Space, x, ev, evaluator: Evaluator, order: str, optimizer: str) -> dict:
    """One line of the trial log: a failed evaluation has ``failed`` (its reasons) and no cost."""
    return {
        "trial": index,
        "x": dict(zip(space.names, map(float, x))),
        "P": space.to_P(x).tolist(),
        **({"failed": ev.failed, "cost": None} if ev.failed else {"cost": ev.cost, "cost_std": ev.cost_std}),
        "episode_costs": ev.costs,
        "cost_terms": ev.terms,
        "metrics": ev.metrics,
        **ev.extra,
        "seeds": list(evaluator.seeds),
        "engine": evaluator.engine,
        "order": order,
        "optimizer": optimizer,
        "eval_s": round(ev.eval_s, 4),
        "time": time.time(),
    }


def _stop_reason(state: TuneState, budget_s: float | None, max_failures: int) -> str | None:
    if state.failures_in_a_row >= max_failures:
        return f"{state.failures_in_a_row} evaluations in a row failed (--max-failures {max_failures})"
    if budget_s is not None and state.spent_s >= budget_s:
        return f"the budget of {budget_s / 60:g} min is spent ({state.spent_s / 60:.1f} min)"
    return None


def trial_line(record: dict, state: TuneState, calls: int) -> str:
    """One line of progress per evaluation (a lab tune's, each of which takes a while)."""
    head = f"trial {record['trial']} ({len(state.scored)}/{calls} scored, {state.spent_s / 60:.1f} min)"
    sim = f", sim {record['sim_cost']:.3f}" if record.get("sim_cost") is not None else ""
    if record.get("failed"):
        return f"{head}: FAILED: {record['failed']}{sim}"
    return f"{head}: cost {record['cost']:.3f}{sim}; best {state.best['cost']:.3f}"


def finish(task: Task, space: Space, out: Path, state: TuneState, conf: dict, stopped: str | None = None) -> dict:
    best = state.best
    controller = space.base.with_P(best["P"])
    best_path = out / "best.toml"
    write_text_atomic(
        best_path,
        dumps_controller(
            controller,
            meta={
                "task": task.id,
                "cost": best["cost"],
                "trial": best["trial"],
                "optimizer": conf["optimizer"],
                "seed": conf["seed"],
                "episode_seeds": conf["episode_seeds"],
                "order": conf["order"],
            },
        ),
    )
    summary = {
        "task": task.id,
        "optimizer": conf["optimizer"],
        "engine": conf["engine"],
        "order": conf["order"],
        "seed": conf["seed"],
        "evaluations": len(state.scored),
        "failed": len(state.trials) - len(state.scored),
        **({"stopped": stopped} if stopped else {}),
        "best_cost": best["cost"],
        "best_cost_std": best["cost_std"],
        "best_trial": best["trial"],
        "best_params": str(best_path),
        "best_P": best["P"],
        "optimizer_s": round(state.optimizer_s, 3),
        "episode_s": round(state.episode_s, 3),
        "episode_seeds": conf["episode_seeds"],
        "trials": str(out / TRIALS),
    }
    write_json(out / "summary.json", summary)
    return summary
