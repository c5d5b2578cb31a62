"""Shared test helpers (imported by the tests; fixtures live in conftest.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from lcv.tasks.base import Task

# Never scout the real network from tests; every zenoh config in tests pins 127.0.0.1.
os.environ.setdefault("LCV_TEST", "1")


def process_running(pid) -> bool:
    """A running process: /proc has it and it is not a zombie (exited, not yet reaped; the
    container's init may be slow to reap). A pid that vanishes while /proc is read (ENOENT or ESRCH,
    depending on the moment) or None is not running."""
    try:
        status = Path(f"/proc/{int(pid)}/status").read_text()
    except (OSError, TypeError):
        return False
    return "State:\tZ" not in status


def process_program(pid) -> str | None:
    """argv[0] of a process, or None once it is gone (read or not, it may exit meanwhile)."""
    try:
        return Path(f"/proc/{int(pid)}/cmdline").read_bytes().split(b"\0")[0].decode()
    except OSError:
        return None


def thread_cpus(pid) -> list[set[int]]:
    """The CPUs each thread of a running process may run on."""
    out = []
    for tid in os.listdir(f"/proc/{int(pid)}/task"):
        try:
            out.append(os.sched_getaffinity(int(tid)))
        except OSError:  # the thread ended meanwhile
            pass
    return out


def run_cli(*args, timeout=120, **kw) -> subprocess.CompletedProcess:
    """Run ``lcv ARGS`` in a subprocess (its own process group), capture output."""
    return subprocess.run(
        [sys.executable, "-m", "lcv", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        start_new_session=True,
        **kw,
    )


def plain_episode(task: Task, controller, pos0, vel0, order: str, steps: int):
    """A plain per-robot evaluation of the law: each robot sees only the *other* robots
    (K = N - 1, leading shape ()), one robot at a time. Independent of the batch engine's
    masking, broadcasting and tick code. Returns pos (T+1, N, 2)."""
    X, V = pos0.astype(float).copy(), vel0.astype(float).copy()
    N = len(X)
    env = None if task.environment is None else task.environment.initial()
    out = [X.copy()]
    for _ in range(steps):
        snapshot_X, snapshot_V = X.copy(), V.copy()
        newV = V.copy()
        for i in range(N):
            src_X, src_V = (X, V) if order == "sequential" else (snapshot_X, snapshot_V)
            others = np.array([j for j in range(N) if j != i], dtype=int)
            view = task.view(
                i,
                src_X[i].copy(),
                src_V[i].copy(),
                others,
                src_X[others],
                src_V[others],
                np.ones(N - 1, dtype=bool),
                env,
            )
            v = task.command(controller, view)
            if order == "sequential":
                X[i] = X[i] + v * task.dt_s
                V[i] = v
            else:
                newV[i] = v
        if order == "synchronous":
            X = X + newV * task.dt_s
            V = newV
        if env is not None:
            env = task.environment.update(env, X)
        out.append(X.copy())
    return np.stack(out)


def cli(*args, cwd=None) -> tuple[int, str, str]:
    """``lcv ARGS`` in this process (deploy.cli.main): (exit code, stdout, stderr). For commands
    that must refuse their input before any work; run_cli for everything that runs."""
    import contextlib
    import io

    from lcv.deploy.cli import main

    out, err = io.StringIO(), io.StringIO()
    old = os.getcwd()
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main([str(a) for a in args])
    finally:
        os.chdir(old)
    return code, out.getvalue(), err.getvalue()


def quiet(*args, **kwargs):
    """A ``say`` that prints nothing (swarm launches in tests)."""


def batch_positions(task, order: str, seed: int, steps: int, controller=None, switches=None):
    """pos (T+1, N, 2) of one batch-engine episode."""
    from lcv.world.batch import run, spawns

    controller = controller or task.preset
    r = run(task, controller, *spawns(task, [seed]), order=order, steps=steps, record=True, switches=switches)
    return r.pos[:, 0]


def lab_swarm(inv, out: Path, duration_s: float = 30.0, world_args: tuple = ()):
    """A real-time swarm of ``inv``'s robots against the lab in a box (world, agents and the lab
    process), with the inventory resolved into ``out``; the world runs ``duration_s`` at most
    (``world_args``: more of the world's flags). Use it as a context manager; the lab writes
    lab.json and lab-commands.jsonl into ``out``."""
    from lcv import tasks
    from lcv.deploy import lab
    from lcv.deploy.local import LocalSwarm

    resolved = str(lab.write_resolved(inv, out))
    return LocalSwarm(
        tasks.make(inv.task, inv.scenario),
        ids=inv.ids,
        realtime=True,
        log_dir=out / "logs",
        world_args=("--inventory", resolved, "--duration", str(duration_s), "--out", str(out), *world_args),
        agent_args=("--inventory", resolved),
        say=lambda *a, **k: None,
        sidecars=(("lab", ["lcv.world.lab", "--inventory", resolved, "--out", str(out)], out / "lab.ready"),),
    )


def stop_group(p: subprocess.Popen, grace_s: float = 10.0) -> None:
    """SIGTERM a process started in a session of its own (its whole group), SIGKILL after grace_s."""
    from lcv.deploy.local import stop_groups

    stop_groups([p], grace_s)
