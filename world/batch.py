"""The batch engine: holonomic kinematics ``x += v dt`` for B parameter sets x N robots at once.

The law is the agent's, bitwise: lcv.law vectorised over the batch with numpy, or, where this
machine has a C compiler, the same law row by row in C (lcv.kernel, several times faster; both
held to lcv.lean by tests). Two update orders (EXPERIMENTS.md):

- ``sequential`` (the authors'): within a tick robot 0 measures, computes and moves, then robot 1
  measures the *new* position of robot 0, and so on.
- ``synchronous``: every robot measures the same snapshot, then all move.

What a tick does (moves, environment, cost, recording) is ``world.tick``, shared with the
lockstep and real-time worlds; the environment (search-point counters) is updated once per tick
after all moves, then the cost terms are read.
"""

from __future__ import annotations

import functools
import logging
import multiprocessing
import os
import threading
import time
from collections.abc import Mapping
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

import numpy as np

from lcv import kernel
from lcv.controller import Controller
from lcv.tasks.base import Task, Trajectory, total_cost

from .tick import WorldState, run_levels

ORDERS = ("sequential", "synchronous")
log = logging.getLogger("lcv.batch")
#: The caller's share of a batch when the worker pool starts cold (measured here: a spawned
#: worker computes after about 0.3 s, a 10^4-row Monte Carlo takes 0.8 s of one core).
COLD_SHARE = 0.6


@functools.cache
def keep_freed_memory() -> None:
    """Ask glibc to keep freed blocks up to 64 MB in the heap instead of returning them to the
    system: an engine step allocates and frees arrays of (B, N, 2) floats, hundreds of kB each,
    which glibc otherwise maps and unmaps every time, paying page faults (31 % of the Monte
    Carlo's engine time here). At most 256 MB of freed memory stays with the process. Once per
    process (cached); nothing on other C libraries."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
        libc.mallopt(M_MMAP_THRESHOLD, 64 << 20)
        libc.mallopt(M_TRIM_THRESHOLD, 256 << 20)
    except (OSError, AttributeError):  # not glibc
        pass


@dataclass
class BatchResult:
    """Outcome of a batch run over B rows.

    cost (B,): total cost; cost_terms: term -> (B,) totals (empty for a task without a cost).
    state: the final WorldState; with record=True it holds every tick (``state.trajectory(b)``).
    """

    cost: np.ndarray | None
    cost_terms: dict[str, np.ndarray]
    state: WorldState | None = None

    @property
    def costs(self) -> np.ndarray:
        """(B,) total costs; a ValueError for a task without a cost."""
        if self.cost is None:
            raise ValueError("this task has no cost")
        return self.cost

    def trajectory(self, task: Task, b: int = 0) -> Trajectory:
        """The recorded episode of row b."""
        if self.state is None or not self.state.record:
            raise ValueError("run with record=True to get trajectories")
        return self.state.trajectory(b)

    @property
    def pos(self) -> np.ndarray:
        """(T+1, B, N, 2) recorded positions [m] (record=True only)."""
        return self._recorded("pos")

    @property
    def vel(self) -> np.ndarray:
        """(T+1, B, N, 2) recorded velocities [m/s] (record=True only)."""
        return self._recorded("vel")

    def _recorded(self, name: str) -> np.ndarray:
        if self.state is None or not self.state.record:
            raise ValueError("run with record=True to get recorded states")
        return self.state.recorded()[name]


def spawns(task: Task, seeds) -> tuple[np.ndarray, np.ndarray]:
    """Initial states for a list of seeds: pos (B, N, 2), vel (B, N, 2)."""
    states = [task.spawn(np.random.default_rng(int(s))) for s in seeds]
    return np.stack([p for p, _ in states]), np.stack([v for _, v in states])


def _batched_P(P: np.ndarray, B: int, shape: tuple[int, int]) -> np.ndarray:
    P = np.asarray(P, dtype=float)
    if P.shape == shape:
        return np.broadcast_to(P, (B,) + shape)
    if P.shape != (B,) + shape:
        raise ValueError(f"P has shape {P.shape}, expected {shape} or {(B,) + shape}")
    return P


class Stopped(Exception):
    """A run ended early because its ``stop`` event was set."""


def run(
    task: Task,
    controller: Controller,
    pos0: np.ndarray,
    vel0: np.ndarray,
    P: np.ndarray | None = None,
    order: str = "sequential",
    steps: int | None = None,
    record: bool = False,
    switches: Mapping[int, np.ndarray] | None = None,
    stop: threading.Event | None = None,
) -> BatchResult:
    """Run B episodes in lockstep.

    pos0, vel0 (B, N, 2): initial states. P: None (the controller's), (m, n) shared, or (B, m, n)
    one per row. switches: {tick k: P} replaces P from tick k on (a hot-swap, as in the world).
    stop: once set, the run raises Stopped at its next tick (run_parallel's threads: a Ctrl-C or
    a failure in one ends the others within a tick).
    """
    if order not in ORDERS:
        raise ValueError(f"unknown order {order!r}; choose from {ORDERS}")
    keep_freed_memory()
    steps = task.steps if steps is None else steps
    state = WorldState(task, pos0, vel0, record=record, robots_fence=True)  # no robot applies it here
    B = state.pos.shape[0]
    shape = controller.shape
    Pb = np.asfortranarray(_batched_P(controller.P_array if P is None else P, B, shape))
    switches = {int(k): np.asfortranarray(_batched_P(v, B, shape)) for k, v in (switches or {}).items()}
    compiled = kernel.for_task(task, controller)  # the same commands, row by row in C (lcv.kernel)

    def commands(J: np.ndarray, P: np.ndarray) -> np.ndarray:
        """Commands (B, |J|, 2) [m/s] of robots J for the state as it is now, with P (B, m, n)."""
        if compiled is None:
            return task.command(controller, state.view(J), P[:, None])
        return compiled(state.pos, state.vel, state.env or None, J, P)

    for tick in range(steps):
        if stop is not None and stop.is_set():
            raise Stopped(f"stopped at tick {tick}")
        if tick in switches:
            Pb = switches[tick]
        run_levels(state, order, lambda J, P=Pb: commands(J, P))
    result = BatchResult(cost=total_cost(state.totals), cost_terms=state.totals, state=state if record else None)
    return result


def default_workers() -> int:
    """Processes for large batches: one per core."""
    return max(1, min(os.cpu_count() or 1, 8))


_POOL: ProcessPoolExecutor | None = None
_POOL_SIZE = 0
_POOL_LOCK = threading.Lock()


def worker_pool(workers: int) -> tuple[ProcessPoolExecutor, bool]:
    """Spawned worker processes for batch rows, started once and reused (``workers`` - 1 of them:
    the caller computes one share itself), and whether they were started by this call (cold:
    their interpreters still start and import the engine, about 0.3 s here). Processes, not
    threads: an engine step is many short numpy calls, and handing the GIL between threads costs
    more here than the calls save."""
    global _POOL, _POOL_SIZE
    size = max(1, workers - 1)
    with _POOL_LOCK:
        cold = _POOL is None or _POOL_SIZE < size
        if cold:
            if _POOL is not None:
                _POOL.shutdown(cancel_futures=True)
            _POOL = ProcessPoolExecutor(
                size,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_exit_with_parent,
                initargs=(os.getpid(),),
            )
            _POOL_SIZE = size
        assert _POOL is not None
        return _POOL, cold


def _exit_with_parent(parent_pid: int) -> None:
    """In each worker: exit once the process that started the pool is gone, even when it was
    SIGKILLed (an orphaned worker would otherwise wait on its queue forever)."""

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def shutdown_workers() -> None:
    """Stop the worker processes (they are also stopped at interpreter exit)."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is not None:
            _POOL.shutdown(cancel_futures=True)
            _POOL = None


def run_parallel(
    task: Task,
    controller: Controller,
    pos0: np.ndarray,
    vel0: np.ndarray,
    P: np.ndarray | None = None,
    workers: int | None = None,
    min_rows_per_worker: int = 1000,
    **kw,
) -> BatchResult:
    """``run`` with the rows split over ``workers`` (default: one per core); rows are independent,
    so the result is bitwise that of one ``run`` call. Small batches run in the calling thread.

    Where the C kernel serves the law (lcv.kernel), the shares run in threads of this process:
    the kernel computes without the GIL, and threads start at once. Otherwise they run in worker
    processes (numpy's short calls hold the GIL too often for threads to help), started once and
    reused; if those died (killed, out of memory), their rows are rerun here with a warning, and
    the next call starts new ones. Workers are spawned, so a script calling this needs the usual
    ``if __name__ == "__main__":`` guard."""
    from . import cluster

    client = cluster.current()
    if client is not None and not kw.get("record"):  # a Dask cluster in use: the rows go there
        return cluster.run_rows(client, task, controller, pos0, vel0, P, **kw)
    B = pos0.shape[0]
    workers = default_workers() if workers is None else workers
    chunks = min(workers, max(1, B // min_rows_per_worker))
    if chunks == 1:
        return run(task, controller, pos0, vel0, P=P, **kw)
    rows_P = np.asarray(P) if P is not None and np.ndim(P) == 3 else None  # one P per row: split too

    def shares(bounds: list[int]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
        return [(pos0[a:b], vel0[a:b], P if rows_P is None else rows_P[a:b]) for a, b in zip(bounds, bounds[1:])]

    if kernel.for_task(task, controller) is not None:
        (a, v, p), *theirs = shares([round(k * B / chunks) for k in range(chunks + 1)])
        stop = threading.Event()
        with ThreadPoolExecutor(chunks - 1, thread_name_prefix="lcv-batch") as threads:
            try:
                running = [threads.submit(run, task, controller, *rows, stop=stop, **kw) for rows in theirs]
                here = run(task, controller, a, v, P=p, **kw)  # this thread's share: a Ctrl-C lands here
                return _concat([here] + [f.result() for f in running])
            except BaseException:
                stop.set()  # the other threads end at their next tick, not at the end of their rows
                raise
    pool, cold = worker_pool(chunks)
    # a cold pool's workers start late: the caller takes COLD_SHARE of the rows instead of 1/chunks
    share = max(1.0 / chunks, COLD_SHARE) if cold else 1.0 / chunks
    here = round(B * share)
    (pos_here, vel_here, P_here), *theirs = shares(
        [0, here] + [here + round(k * (B - here) / (chunks - 1)) for k in range(1, chunks)]
    )
    futures: list = []
    try:
        futures = [pool.submit(run, task, controller, a, v, P=p, **kw) for a, v, p in theirs]
    except BrokenProcessPool:  # the pool lost its workers while idle
        futures = [None] * len(theirs)
    results = [run(task, controller, pos_here, vel_here, P=P_here, **kw)]
    for (a, v, p), fut in zip(theirs, futures):
        result = _from_worker(fut)
        if result is None:
            log.warning("batch worker processes died; rerunning %d rows here", len(a))
            shutdown_workers()
            result = run(task, controller, a, v, P=p, **kw)
        results.append(result)
    return _concat(results)


def _from_worker(fut) -> BatchResult | None:
    """A worker's result; None if there is no future or its workers died."""
    try:
        return None if fut is None else fut.result()
    except BrokenProcessPool:
        return None


def _concat(results: list[BatchResult]) -> BatchResult:
    """Rows of several runs as one result (recorded states are not joined: run_parallel is for
    costs; record in one ``run``)."""
    first = results[0]
    return BatchResult(
        cost=None if first.cost is None else np.concatenate([r.cost for r in results]),
        cost_terms={k: np.concatenate([r.cost_terms[k] for r in results]) for k in first.cost_terms},
    )
