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
from lcv.errors import UserError
from lcv.files import json_text, write_json, write_text_atomic
from lcv.tasks.base import Task

from . import optimizers
from .evaluate import Evaluator
from .space import Space

TRIALS = "trials.jsonl"


@dataclass
class TuneState:
    trials: list[dict] = field(default_factory=list)
    optimizer_s: float = 0.0
    episode_s: float = 0.0

    @property
    def best(self) -> dict:
        """The best trial so far (a ValueError before the first)."""
        if not self.trials:
            raise ValueError("no trial yet")
        return min(self.trials, key=lambda t: t["cost"])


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
) -> dict:
    """Run (or resume) a tune; returns the summary dict (also written to summary.json).
    ``parallel``: points proposed per round after the initial design, evaluated together."""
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
    if state.trials:
        xs = [np.array([t["x"][n] for n in space.names]) for t in state.trials]
        opt.replay(xs, [t["cost"] for t in state.trials])
        state.optimizer_s += time.perf_counter() - t0
    wall0 = time.perf_counter()
    while len(state.trials) < calls:
        n = min(opt.batch, calls - len(state.trials))
        t = time.perf_counter()
        xs = opt.ask(n)
        state.optimizer_s += time.perf_counter() - t
        t = time.perf_counter()
        evals = evaluator.evaluate(space.to_Ps(xs))
        state.episode_s += time.perf_counter() - t
        for x, ev in zip(xs, evals):
            record = {
                "trial": len(state.trials),
                "x": dict(zip(space.names, map(float, x))),
                "P": space.to_P(x).tolist(),
                "cost": ev.cost,
                "cost_std": ev.cost_std,
                "episode_costs": ev.costs,
                "cost_terms": ev.terms,
                "metrics": ev.metrics,
                "seeds": list(evaluator.seeds),
                "engine": evaluator.engine,
                "order": order,
                "optimizer": optimizer,
                "eval_s": round(ev.eval_s, 4),
                "time": time.time(),
            }
            _append(trials_path, record)  # durable before the optimizer hears of it
            state.trials.append(record)
        t = time.perf_counter()
        opt.tell(xs, [ev.cost for ev in evals])
        state.optimizer_s += time.perf_counter() - t
        if show_progress:
            progress_bar(len(state.trials), calls, state.best["cost"], time.perf_counter() - wall0)
    return finish(task, space, out, state, conf)


def finish(task: Task, space: Space, out: Path, state: TuneState, conf: dict) -> dict:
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
        "evaluations": len(state.trials),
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
