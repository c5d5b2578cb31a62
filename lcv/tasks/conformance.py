"""A conformance check every task passes (PettingZoo's ``parallel_api_test`` idea).

``check(task)`` raises ConformanceError with what is wrong; it exercises the spawn, the preset,
the zero-neighbour case, coincident robots, the cost and the metrics.
"""

from __future__ import annotations

import numpy as np

from .. import lean, measures
from ..controller import Controller
from ..errors import LcvError
from ..law import measure
from ..measures import LocalView, Measurements
from .base import Task, TaskDef, Trajectory


class ConformanceError(LcvError):
    pass


def _require(ok: bool, task: Task, what: str) -> None:
    if not ok:
        raise ConformanceError(f"task '{task.id}': {what}")


def lone_view(task: Task, i: int, pos: np.ndarray, vel: np.ndarray, others: np.ndarray) -> LocalView:
    """A single-robot view of robot i at pos with the given other robots (K, 2) at rest."""
    K = len(others)
    nb = np.resize(np.delete(np.arange(task.n_robots), i), K) if task.n_robots > 1 else np.zeros(K, dtype=int)
    return task.view(i, pos, vel, nb, others.reshape(K, 2), np.zeros((K, 2)), np.ones(K, dtype=bool))


def check(task: Task | TaskDef, seeds=(0, 1, 2)) -> None:
    """Raise ConformanceError unless ``task`` satisfies the task contract. A TaskDef (what
    ``lcv.register_task`` takes) is checked as its default scenario."""
    if isinstance(task, TaskDef):
        task = task.default
    N = task.n_robots
    _require(np.shape(task.preset.P) == task.preset.shape, task, "preset P has the wrong shape")
    _require(task.dt_s > 0 and task.steps > 0 and N >= 1, task, "dt, steps and robots must be positive")
    _require(task.group_of.shape == (N,), task, "groups must have one entry per robot")
    _require(task.preset.max_speed_mps <= task.max_speed_mps, task, "the preset is faster than the task's top speed")
    task.check_controller(task.preset, f"task {task.id}: preset")
    if task.goals is not None:
        _require(task.goals.shape == (N, 2), task, "goals must be (N, 2)")
    for seed in seeds:
        pos, vel = task.spawn(np.random.default_rng(seed))
        _require(pos.shape == (N, 2) and vel.shape == (N, 2), task, f"spawn(seed {seed}) must give (N, 2) arrays")
        _require(len({tuple(p) for p in pos}) == N, task, f"spawn(seed {seed}) has coincident robots")
        _require(bool(np.isfinite(pos).all() and np.isfinite(vel).all()), task, "spawn is not finite")
        again, _ = task.spawn(np.random.default_rng(seed))
        _require(np.array_equal(pos, again), task, "spawn is not deterministic in its seed")
    pos, vel = task.spawn(np.random.default_rng(seeds[0]))
    cases = {
        "no neighbour": np.zeros((0, 2)),
        "a coincident robot": pos[:1].copy(),
        "a neighbour at the sensing range": pos[:1] + [task.sensing.range_m, 0.0],
    }
    for label, others in cases.items():
        v = task.command(task.preset, lone_view(task, 0, pos[0], vel[0], others))
        _require(v.shape == (2,) and bool(np.isfinite(v).all()), task, f"command with {label} is {v}")
        _require(
            float(np.hypot(*v)) <= task.preset.max_speed_mps * (1 + 1e-12),
            task,
            f"command with {label} exceeds the speed limit",
        )
    environment = task.environment
    env = None if environment is None else environment.initial((1,))
    if environment is not None and env is not None:
        after = environment.update(env, pos[None])
        _require(
            set(after) == set(env) and all(after[k].shape == env[k].shape for k in env),
            task,
            "the environment's update must keep its arrays' names and shapes",
        )
    if task.cost is not None:
        terms = task.cost(task, pos[None], env)
        _require(
            bool(terms) and all(np.shape(t) == (1,) and np.isfinite(t).all() for t in terms.values()),
            task,
            "cost terms must be finite (L,) arrays",
        )
    traj = Trajectory(
        task=task,
        pos=np.stack([pos, pos + 0.1]),
        vel=np.stack([vel, vel]),
        env={} if env is None else {k: np.repeat(v, 2, axis=0) for k, v in env.items()},
    )
    metrics = task.metrics(traj)
    _require(isinstance(metrics, dict) and bool(metrics), task, "metrics must be a non-empty dict")


# --- the lean single-robot law against the batch engine's rows ------------------------------------
def lean_view(
    task: Task, b: int, i: int, pos: np.ndarray, vel: np.ndarray, env: dict[str, np.ndarray] | None
) -> lean.View:
    """Robot i's view of row b of a state pos, vel (B, N, 2), env {name: (B, ...)}: every other
    robot a candidate, in robot order, as the batch engine's view has them."""
    g = task.group_ids
    fields = (
        {}
        if task.environment is None
        else task.environment.robot_fields(None if env is None else {k: v[b].tolist() for k, v in env.items()})
    )
    return lean.View(
        pos=(float(pos[b, i, 0]), float(pos[b, i, 1])),
        vel=(float(vel[b, i, 0]), float(vel[b, i, 1])),
        group=g[i],
        nb_pos=pos[b].ravel().tolist(),
        nb_vel=vel[b].ravel().tolist(),
        nb_group=g,
        skip=i,
        sensing=task.sensing,
        goal=None if task.goal_points is None else task.goal_points[i],
        **fields,
    )


def _layouts(task: Task, pos: np.ndarray, vel: np.ndarray, env: dict[str, np.ndarray] | None):
    """(layout, J, the batch engine's view of robots J) for the state pos, vel (B, N, 2): the
    synchronous layout (every robot, (B, N)) and the sequential one (each robot alone, (B, 1))."""
    N = pos.shape[1]
    everyone, not_self = np.arange(N), ~np.eye(N, dtype=bool)
    for layout, J in [("synchronous", everyone)] + [("sequential", np.array([i])) for i in range(N)]:
        yield (
            layout,
            J,
            task.view(J, pos[:, J], vel[:, J], everyone, pos[:, None], vel[:, None], not_self[J], env, robot_axis=True),
        )


def _differs(a: float, b: float) -> bool:
    return not (a == b or (a != a and b != b))


def lean_mismatches(
    task: Task,
    controller: Controller,
    pos: np.ndarray,
    vel: np.ndarray,
    env: dict[str, np.ndarray] | None = None,
    limit: int = 10,
) -> list[str]:
    """Where the lean single-robot law (lcv.lean) differs from the batch engine's rows, for the
    state pos, vel (B, N, 2) (env: {name: (B, ...)}): every measurement the task provides (by
    value), the controller's S and V (by value), and the command (bit for bit), both in the
    synchronous layout (B, N) and the sequential one (B, 1). Empty when they agree."""
    B = pos.shape[0]
    provided = [n for names in task.measurements() for n in names]
    law = lean.Law.of(controller, task.goal_tolerance_m)
    out: list[str] = []
    for layout, J, view in _layouts(task, pos, vel, env):
        m = Measurements(view)
        S, V = measure(controller, m)
        cmd = task.command(controller, view)
        for b in range(B):
            for col, i in enumerate(J):
                lv = lean_view(task, b, int(i), pos, vel, env)
                row = lean.Row(lv)
                where = f"{layout} row {b} robot {i}"
                for name in provided:
                    if name in measures.SCALARS:
                        pairs = [(float(m.scalar(name)[b, col]), row.scalar(name))]
                    else:
                        pairs = list(zip(m.vector(name)[b, col].tolist(), row.vector(name)))
                    if any(_differs(a, c) for a, c in pairs):
                        out.append(
                            f"{where}: measure {name}: batch {[a for a, _ in pairs]}, lean {[c for _, c in pairs]}"
                        )
                lS, lV = law.measure(row)
                for k, s in enumerate(controller.scalars):
                    if _differs(float(S[b, col, k]), lS[k]):
                        out.append(f"{where}: scalar {s.name}: batch {float(S[b, col, k])!r}, lean {lS[k]!r}")
                for j, v in enumerate(controller.vectors):
                    if any(_differs(float(a), c) for a, c in zip(V[b, col, j], lV[j])):
                        out.append(f"{where}: vector {v.name}: batch {V[b, col, j].tolist()}, lean {lV[j]}")
                got = np.array(law.command(lv))
                if got.tobytes() != np.ascontiguousarray(cmd[b, col]).tobytes():
                    out.append(f"{where}: command: batch {cmd[b, col].tolist()}, lean {got.tolist()}")
                if len(out) >= limit:
                    return out
    return out


# --- the compiled law (lcv.kernel) against the batch engine's rows --------------------------------
def kernel_mismatches(
    task: Task,
    controller: Controller,
    pos: np.ndarray,
    vel: np.ndarray,
    env: dict[str, np.ndarray] | None = None,
    lib=None,
    limit: int = 10,
) -> list[str]:
    """Where the C kernel's commands differ (bit for bit) from the numpy law's, for the state
    pos, vel (B, N, 2) (env: {name: (B, ...)}), in the synchronous layout and the sequential one:
    the batch engine's entry (``for_task``) on the whole state, and a robot's (``view_law``) on
    each robot's lean View. ``lib``: a kernel library other than this machine's build. Empty when
    they agree; a ConformanceError if the kernel cannot serve this task and controller."""
    from .. import kernel

    lib = kernel.library() if lib is None else lib
    compiled, one = kernel.for_task(task, controller, lib), kernel.view_law(task, controller, lib)
    _require(compiled is not None and one is not None, task, "the C kernel cannot serve this controller")
    assert compiled is not None and one is not None
    B = pos.shape[0]
    env = None if env is None else {k: np.asarray(v, dtype=float) for k, v in env.items()}
    P = np.broadcast_to(controller.P_array, (B,) + controller.shape)
    out: list[str] = []
    for layout, J, view in _layouts(task, pos, vel, env):
        want = task.command(controller, view, P[:, None])
        got = compiled(pos, vel, env, J, P)
        for b in range(B):
            for col, i in enumerate(J):
                expected = np.ascontiguousarray(want[b, col]).tobytes()
                robot = np.array(one.command(lean_view(task, b, int(i), pos, vel, env)))
                for entry, v in (("C", got[b, col]), ("C for one robot", robot)):
                    if v.tobytes() != expected:
                        out.append(
                            f"{layout} row {b} robot {i}: command: numpy {want[b, col].tolist()}, {entry} {v.tolist()}"
                        )
                if len(out) >= limit:
                    return out
    return out
