"""Where the batch engine's rows run: this machine's threads or worker processes (the default), or a
Dask cluster (``distributed``: a scheduler on this machine, lab computers over SSH, Slurm through
dask-jobqueue).

One seam: ``batch.run_parallel`` hands its rows here when a cluster is in use (``use``, or
``LCV_CLUSTER`` in the environment). The rows are split into ``CHUNKS_PER_WORKER`` chunks per worker;
the task and the controller go to every worker once (``send_once``) (``scatter``), each chunk is one task whose result
lands at its own place, so a chunk a lost worker had is run again and never counted twice, and
the costs are the same, value for value, on any cluster (rows are independent; seeding belongs to
the spawn, never to the placement).

Addresses: ``local:N`` starts a cluster of N worker processes on this machine for the command's
length; ``tcp://HOST:PORT`` joins a running scheduler; ``tls://HOST:PORT`` joins one over mutual
TLS with an identity made by ``lcv pki`` (``identity``: its folder, cert.pem, key.pem, ca.pem): a
scheduler reached over a network must use TLS, and refuses clients without a certificate of its CA.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

from lcv.errors import EpisodeError, UserError

#: chunks per worker a run is split into: enough for a lost worker's share to spread over the
#: others and for uneven chunks to even out, few enough that each chunk's fixed cost (the batch
#: engine's per-tick work, the task's trip) stays small beside its rows
CHUNKS_PER_WORKER = 4
ENV = "LCV_CLUSTER"
ENV_IDENTITY = "LCV_CLUSTER_IDENTITY"

_current: list = []  # the client in use (at most one), set by ``use``
#: what a client raises when its scheduler goes away: connections closed, futures cancelled
LOST = (OSError, TimeoutError, concurrent.futures.CancelledError)


def address_of(client) -> str:
    """The scheduler's address (asked before a run: a client that lost it forgets it)."""
    return str(getattr(client.scheduler, "address", None) or "its address")


def lost(where: str, e: BaseException) -> EpisodeError:
    """The one-line error for the scheduler at ``where`` that went away mid-run."""
    why = (str(e).splitlines() or ["its connection closed"])[0]
    return EpisodeError(
        f"the Dask scheduler at {where} was lost mid-run ({why}): what it had not finished "
        "is not counted (lcv tune --resume DIR continues a tune)"
    )


def current():
    """The Dask client the batch engine sends its rows to, or None (this machine)."""
    return _current[-1] if _current else None


def security(identity: str | Path):
    """distributed's Security for mutual TLS with an lcv pki identity folder."""
    from distributed.security import Security

    d = Path(identity).expanduser()
    files = {name: d / name for name in ("cert.pem", "key.pem", "ca.pem")}
    missing = [str(f) for f in files.values() if not f.is_file()]
    if missing:
        raise UserError(f"--cluster-identity {d}: no {', '.join(missing)} (an identity folder of lcv pki init)")
    return Security(
        tls_ca_file=str(files["ca.pem"]),
        tls_client_cert=str(files["cert.pem"]),
        tls_client_key=str(files["key.pem"]),
        require_encryption=True,
    )


def connect(address: str, identity: str | Path | None = None, timeout_s: float = 10.0):
    """A Dask client for ``address`` (see the module's docstring); a UserError for a malformed one,
    an EpisodeError naming the scheduler that cannot be reached or refused us."""
    from lcv.extras import require

    require("cluster", what=f"--cluster {address}")
    from distributed import Client, LocalCluster

    if address.startswith("local:"):
        try:
            n = int(address.split(":", 1)[1])
        except ValueError:
            n = 0
        if n < 1:
            raise UserError(f"--cluster {address}: local:N takes a number of workers, 1 or more")
        cluster = LocalCluster(
            n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address="127.0.0.1:0"
        )
        return Client(cluster)
    if not address.startswith(("tcp://", "tls://")):
        raise UserError(f"--cluster {address}: expected local:N, tcp://HOST:PORT or tls://HOST:PORT")
    host = address.split("://", 1)[1].rsplit(":", 1)[0]
    if address.startswith("tcp://") and host not in ("127.0.0.1", "localhost", "[::1]"):
        raise UserError(f"--cluster {address}: a scheduler off this machine is reached over TLS (tls://...)")
    sec = None
    if address.startswith("tls://"):
        identity = identity or os.environ.get(ENV_IDENTITY)
        if not identity:
            raise UserError(f"--cluster {address}: give --cluster-identity DIR (an identity of lcv pki init)")
        sec = security(identity)
    try:
        return Client(address, security=sec, timeout=timeout_s)
    except (OSError, TimeoutError) as e:
        raise EpisodeError(f"the Dask scheduler at {address} could not be reached or refused us: {e}") from None


@contextlib.contextmanager
def use(address: str | None = None, identity: str | Path | None = None, client=None):
    """While inside: the batch engine's rows go to this cluster (a client given, an address, or
    ``$LCV_CLUSTER``; none of them: this machine). A cluster this call started is stopped after."""
    address = address or (None if client is not None else os.environ.get(ENV))
    own = client is None and address is not None
    if own and address is not None:
        client = connect(address, identity)
    if client is None:
        yield None
        return
    _current.append(client)
    # a lost scheduler is said once, by ``lost``: not by the client's retries, each with a traceback
    names = [n for n in logging.root.manager.loggerDict if n.startswith("distributed")] + ["tornado", "asyncio"]
    quiet = {name: logging.getLogger(name).level for name in ["distributed", *names]}
    for name in quiet:
        logging.getLogger(name).setLevel(logging.CRITICAL)
    try:
        if own and address is not None and address.startswith("local:"):  # its dashboard, on a free port
            import importlib.util

            needs = "" if importlib.util.find_spec("bokeh") else " (pip install bokeh to see it)"
            print(f"Dask cluster {address}: dashboard {client.dashboard_link}{needs}", file=sys.stderr, flush=True)
        yield client
    finally:
        _current.pop()
        for key in [k for k in _sent if k[0] == id(client)]:  # its futures go with it
            del _sent[key]
        if own:
            cluster = client.cluster
            client.close()
            if cluster is not None:
                cluster.close()
        for name, level in quiet.items():
            logging.getLogger(name).setLevel(level)


_sent: dict[tuple[int, int], tuple[object, object]] = {}  # (client, object) ids -> (object, its future)


def send_once(client, *objects) -> list:
    """Futures of ``objects`` on every worker, each sent once per client (a tune's task, controller
    and spawns go out with its first evaluation, not with every one)."""
    out, todo = [], []
    for obj in objects:
        held = _sent.get((id(client), id(obj)))
        out.append(held[1] if held is not None and held[0] is obj else None)
        if out[-1] is None:
            todo.append(obj)
    if todo:
        for obj, fut in zip(todo, client.scatter(todo, broadcast=True, hash=False)):
            _sent[(id(client), id(obj))] = (obj, fut)
    return [_sent[(id(client), id(obj))][1] for obj in objects]


def _run_chunk(task, controller, pos0, vel0, P, kw):
    from .batch import run

    return run(task, controller, pos0, vel0, P=P, **kw)


def chunk_bounds(rows: int, workers: int, chunk_rows: int | None = None) -> list[int]:
    """Where a run of ``rows`` rows is cut for ``workers`` workers: [0, ..., rows]."""
    size = chunk_rows or max(1, -(-rows // (CHUNKS_PER_WORKER * max(1, workers))))
    return list(range(0, rows, size)) + [rows]


def run_rows(client, task, controller, pos0: np.ndarray, vel0: np.ndarray, P, chunk_rows: int | None = None, **kw):
    """``batch.run`` of every row on the cluster, in chunks; the same BatchResult (costs and cost
    terms) as one run on this machine. A progress bar on a terminal, fed by the chunks' futures."""
    from distributed import as_completed

    from .batch import _concat

    if kw.get("record"):
        raise ValueError("recorded runs stay on this machine")  # run_parallel never sends them
    B = pos0.shape[0]
    rows_P = np.asarray(P) if P is not None and np.ndim(P) == 3 else None
    where = address_of(client)
    try:
        bounds = chunk_bounds(B, len(client.scheduler_info()["workers"]), chunk_rows)
        task_f, controller_f = send_once(client, task, controller)
        futures = {}
        for i, (a, b) in enumerate(zip(bounds, bounds[1:])):
            p = P if rows_P is None else rows_P[a:b]
            fut = client.submit(_run_chunk, task_f, controller_f, pos0[a:b], vel0[a:b], p, kw, pure=False, retries=3)
            futures[fut] = i
    except LOST as e:
        raise lost(where, e) from None
    results: list = [None] * len(futures)
    t0, done = time.monotonic(), 0
    show = sys.stderr.isatty()
    try:
        for fut in as_completed(list(futures)):
            results[futures[fut]] = fut.result()  # once per chunk: a rerun elsewhere replaces nothing
            done += 1
            if show:
                bar = "#" * (30 * done // len(futures))
                print(
                    f"\r  [{bar:30s}] {done}/{len(futures)} chunks, {time.monotonic() - t0:.1f} s",
                    end="",
                    file=sys.stderr,
                )
    except LOST as e:
        raise lost(where, e) from None
    finally:
        if show:
            print(file=sys.stderr)
    return _concat(results)


def _score_candidate(task, controller, pos0, vel0, P, order):
    """One candidate P on every spawn (rows): costs (E,), cost terms {name: (E,)}, the first
    spawn's metrics; recorded on the worker, so only these travel back."""
    from .batch import run

    E = pos0.shape[0]
    res = run(task, controller, pos0, vel0, P=np.repeat(P[None], E, axis=0), order=order, record=True)
    return res.costs, dict(res.cost_terms), task.metrics(res.trajectory(task, 0))


def score_candidates(client, task, controller, pos0: np.ndarray, vel0: np.ndarray, Ps: np.ndarray, order: str):
    """A tune's candidates Ps (K, m, n), each on the spawns pos0, vel0 (E, N, 2), one task per
    candidate, so the K asks of a batch keep K workers busy: [(costs, terms, metrics)] in order,
    the numbers ``BatchEvaluator`` computes on this machine."""
    where = address_of(client)
    try:
        task_f, controller_f, pos_f, vel_f = send_once(client, task, controller, pos0, vel0)
        futures = [
            client.submit(
                _score_candidate, task_f, controller_f, pos_f, vel_f, np.asarray(P), order, pure=False, retries=3
            )
            for P in Ps
        ]
        return client.gather(futures)
    except LOST as e:
        raise lost(where, e) from None


def add_arguments(p) -> None:
    """--cluster and --cluster-identity, for the commands whose episodes may run on a cluster."""
    p.add_argument(
        "--cluster",
        metavar="ADDRESS",
        help=f"run the episodes on a Dask cluster: local:N (N worker processes here), tcp://127.0.0.1:PORT, "
        f"or tls://HOST:PORT (default: ${ENV}, else this machine)",
    )
    p.add_argument(
        "--cluster-identity",
        metavar="DIR",
        help=f"with tls://: this client's identity, a folder of lcv pki init (default: ${ENV_IDENTITY})",
    )
