"""``lcv report DIR [DIR ...]``: pictures and a summary of one or several tunes.

- convergence.png: best cost so far against evaluation, one line per tune (optimizer, seed);
- histogram.png: a Monte Carlo baseline of random P (the paper's figure) with the tuned costs marked;
- best_trajectory.png: an episode of the best P;
- report.json / report.txt: the figures.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lcv import tasks
from lcv.config import load_controller
from lcv.errors import UserError
from lcv.files import human, write_json, write_text_atomic

from .episodes import batch_episode
from .histogram import histogram_png
from .montecarlo import montecarlo
from .pictures import convergence_png, sim_to_real_png, trajectory_png
from .tune import TRIALS, read_trials


def load_run(d: Path) -> dict:
    conf_path = d / "tune.json"
    if not conf_path.exists():
        raise UserError(f"{d}: not a tune folder (no tune.json)")
    conf = json.loads(conf_path.read_text())
    trials = read_trials(d / TRIALS)
    scored = [t for t in trials if not t.get("failed")]
    if not scored:
        raise UserError(f"{d}: the tune has no trial with a cost yet")
    return {
        "dir": d,
        "conf": conf,
        "trials": trials,
        "costs": [t["cost"] for t in scored],
        "best": min(scored, key=lambda t: t["cost"]),
    }


def sim_to_real(run: dict) -> list[dict]:
    """A lab tune's trials: the cost on the lab (None: failed, with why) beside the batch engine's."""
    return [
        {"trial": t["trial"], "lab_cost": t["cost"], "sim_cost": t["sim_cost"], "failed": t.get("failed")}
        for t in run["trials"]
        if "sim_cost" in t
    ]


def report(dirs: list[Path], out: Path, mc_trials: int = 2000, mc_low: float = -1.0, mc_high: float = 1.0) -> dict:
    runs = [load_run(Path(d)) for d in dirs]
    task_ids = {r["conf"]["task"] for r in runs}
    if len(task_ids) != 1:
        raise UserError(f"the tunes are of different tasks: {', '.join(sorted(task_ids))}")
    scenarios = {json.dumps(r["conf"].get("scenario", {}), sort_keys=True) for r in runs}
    if len(scenarios) != 1:
        raise UserError("the tunes are of different scenarios: " + "; ".join(sorted(scenarios)))
    task = tasks.make(task_ids.pop(), runs[0]["conf"].get("scenario"))
    out.mkdir(parents=True, exist_ok=True)
    labels = {}
    for r in runs:
        label = f"{r['conf']['optimizer']} seed {r['conf']['seed']}"
        while label in labels:
            label += "'"
        labels[label] = r
    overall = min(runs, key=lambda r: r["best"]["cost"])
    order = overall["conf"]["order"]
    base = load_controller(overall["dir"] / "best.toml", base=task.preset)
    preset_ep = batch_episode(task, task.preset, order=order, seed=overall["conf"]["episode_seeds"][0])
    marks = {"hand-tuned": preset_ep.cost} if preset_ep.cost is not None else {}
    pictures = {
        "convergence": str(
            convergence_png(
                {k: r["costs"] for k, r in labels.items()},
                out / "convergence.png",
                f"{task.id}: best cost so far",
                marks,
            )
        )
    }
    best_ep = batch_episode(task, base, order=order, seed=overall["conf"]["episode_seeds"][0])
    pictures["best_trajectory"] = str(
        trajectory_png(
            best_ep.trajectory, out / "best_trajectory.png", f"{task.id}: best tuned P, cost {best_ep.cost:.3f}"
        )
    )
    summary = {
        "task": task.id,
        "runs": [
            {
                "dir": str(r["dir"]),
                "optimizer": r["conf"]["optimizer"],
                "seed": r["conf"]["seed"],
                "evaluations": len(r["costs"]),
                "best_cost": r["best"]["cost"],
            }
            for r in runs
        ],
        "best_cost": overall["best"]["cost"],
        "best_dir": str(overall["dir"]),
        "hand_tuned_cost": preset_ep.cost,
    }
    if mc_trials > 0:
        mc, costs = montecarlo(
            task, task.preset, mc_trials, mc_low, mc_high, order=order, seed=overall["conf"]["episode_seeds"][0]
        )
        marks = dict(marks, tuned=overall["best"]["cost"])
        pictures["histogram"] = str(
            histogram_png(
                costs, out / "histogram.png", f"{task.id}: {mc_trials} random P in [{mc_low:g}, {mc_high:g}]", marks
            )
        )
        summary["montecarlo"] = {k: mc[k] for k in ("trials", "low", "high", "min", "median", "percentiles")}
        summary["tuned_beats_all_random"] = bool(overall["best"]["cost"] < mc["min"])
    labs = [(r, sim_to_real(r)) for r in runs if r["conf"]["engine"] == "lab"]
    for k, (r, rows) in enumerate(labs):
        name = "sim_to_real" if len(labs) == 1 else f"sim_to_real_{k}"
        pictures[name] = str(sim_to_real_png(rows, out / f"{name}.png", f"{task.id}: lab against sim ({r['dir']})"))
        summary.setdefault("sim_to_real", {})[str(r["dir"])] = rows
    summary["pictures"] = pictures
    write_json(out / "report.json", summary)
    lines = [
        f"{task.id}: {len(runs)} tune(s); best {summary['best_cost']:.3f} ({summary['best_dir']}); "
        f"hand-tuned {preset_ep.cost:.3f}"
    ]
    for r in summary["runs"]:
        lines.append(
            f"  {r['optimizer']:7s} seed {r['seed']:<4d} {r['evaluations']:4d} evaluations  best {r['best_cost']:.3f}"
        )
    if "montecarlo" in summary:
        m = summary["montecarlo"]
        lines.append(
            f"  Monte Carlo {m['trials']} in [{m['low']:g}, {m['high']:g}]: min {m['min']:.3f}, "
            f"median {m['median']:.3f}"
        )
    for d, rows in summary.get("sim_to_real", {}).items():
        lines.append(f"  sim to real ({d}): trial, cost in the batch engine, cost on the lab")
        for row in rows:
            lab_cost = f"{row['lab_cost']:10.3f}" if row["lab_cost"] is not None else f"FAILED: {row['failed']}"
            lines.append(f"    {row['trial']:4d} {row['sim_cost']:10.3f}  {lab_cost}")
    write_text_atomic(out / "report.txt", "\n".join(lines) + "\n")
    summary["text"] = lines
    return summary


def held_out(task, controllers: dict, seeds, order: str) -> dict:
    """Mean and spread of each controller's cost on the given spawns (batch engine)."""
    from lcv.world import batch

    pos0, vel0 = batch.spawns(task, seeds)
    out = {}
    for name, c in controllers.items():
        costs = batch.run(task, c, pos0, vel0, order=order).costs
        out[name] = {
            "mean": float(np.mean(costs)),
            "std": float(np.std(costs)),
            "min": float(np.min(costs)),
            "max": float(np.max(costs)),
            "costs": costs.tolist(),
        }
    return out


# --- a run's recording ---------------------------------------------------------------------------
def recording_path(path: Path) -> Path | None:
    """The MCAP recording a path names: the file itself, or a run folder's recording.mcap."""
    if path.is_file() and path.suffix == ".mcap":
        return path
    if path.is_dir() and (path / "recording.mcap").is_file() and not (path / "tune.json").exists():
        return path / "recording.mcap"
    return None


def realtime_title(task_id: str, ticks: int, cost: float | None) -> str:
    """The title of a real-time run's picture (the run's own and its report's are the same)."""
    return f"{task_id} real time ({ticks} ticks)" + ("" if cost is None else f": cost {cost:.3f}")


def recording_switches(rec) -> list[int]:
    """Ticks where parameters changed: the run's own list, else its version events."""
    if rec.metadata.get("switches") is not None:
        return [int(k) for k in rec.metadata["switches"]]
    return sorted({int(e["tick"]) for e in rec.events if e.get("kind") == "version" and e.get("version", 0) > 0})


def report_recording(path: Path, out: Path, animate: str | None = None) -> dict:
    """Metrics, cost and a picture from a recording, complete or recovered from a killed world."""
    from lcv.tasks.base import Trajectory, sum_over_ticks, total_cost
    from lcv.world.recording import read

    rec = read(path)
    meta = rec.metadata
    if "task" not in meta or len(rec.tick) == 0:
        raise UserError(f"{path}: not an lcv recording, or it holds no tick")
    task = tasks.make(meta["task"], meta.get("scenario") or None)
    traj = Trajectory(task=task, pos=rec.pos, vel=rec.vel, env=rec.env, cost_terms=rec.terms)
    terms = {k: sum_over_ticks(v) for k, v in rec.terms.items()}
    cost = total_cost(terms)
    span = float(rec.t[-1] - rec.t[0]) if len(rec.t) > 1 else 0.0
    state = "complete" if rec.complete else "recovered from a run that did not finish (killed?)"
    title = meta.get("title") or realtime_title(task.id, len(rec.tick) - 1, cost)
    title += "" if rec.complete else " (partial)"
    out.mkdir(parents=True, exist_ok=True)
    summary = {
        "recording": str(path),
        "complete": rec.complete,
        "task": task.id,
        "scenario": task.scenario.to_json(),
        "ticks": int(len(rec.tick) - 1),
        "span_s": round(span, 3),
        "cost": cost,
        "cost_terms": terms,
        "metrics": task.metrics(traj) if len(rec.tick) > 1 else {},
        "picture": str(trajectory_png(traj, out / "trajectory.png", title, recording_switches(rec))),
    }
    summary["text"] = [
        f"{path}: {state}",
        f"  {summary['ticks']} ticks over {span:.1f} s"
        + (
            ", cost n/a (the wire carries no cost terms)"
            if cost is None and meta.get("source") == "lcv record"
            else ""
            if cost is None
            else f", cost {cost:.3f}"
        ),
        *(f"  {k:32s} {human(v)}" for k, v in summary["metrics"].items()),
    ]
    if animate and len(rec.tick) > 1:
        from .pictures import trajectory_animation

        summary["animation"] = str(trajectory_animation(traj, out / f"trajectory.{animate}", task.id))
        summary["text"].append(f"  animation: {summary['animation']}")
    write_json(out / "report.json", summary)
    return summary
