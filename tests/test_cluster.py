"""Episodes on a real Dask cluster: a scheduler and two workers as their own processes on loopback.
The same Monte Carlo figures as this machine's pool, value for value; a worker killed mid-run
loses and duplicates nothing; a TLS scheduler with the project's own identities refuses a client
without one."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import lcv
from lcv.transport import pki
from lcv.world import cluster
from tests.helpers import run_cli

pytestmark = pytest.mark.slow
distributed = pytest.importorskip("distributed", reason="the cluster extra (pip install 'lcv-swarm[cluster]')")


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Cluster:
    """``dask scheduler`` and ``dask worker`` processes (each in its own process group)."""

    def __init__(self, tmp: Path, workers: int = 2, tls: Path | None = None):
        self.port = free_port()
        self.address = f"{'tls' if tls else 'tcp'}://127.0.0.1:{self.port}"
        tls_args = (
            []
            if tls is None
            else [
                "--tls-ca-file",
                str(tls / "ca.pem"),
                "--tls-cert",
                str(tls / "cert.pem"),
                "--tls-key",
                str(tls / "key.pem"),
            ]
        )
        self.procs: list[subprocess.Popen] = []
        self.logs = tmp
        self._start(
            "scheduler",
            [
                "distributed.cli.dask_scheduler",
                "--host",
                "127.0.0.1",
                "--port",
                str(self.port),
                "--no-dashboard",
                *tls_args,
            ]
            + (["--protocol", "tls"] if tls else []),
        )
        self.workers = [
            self._start(
                f"worker{i}",
                ["distributed.cli.dask_worker", self.address, "--nworkers", "1", "--nthreads", "1", "--no-dashboard"]
                + tls_args,
            )
            for i in range(workers)
        ]

    def _start(self, name: str, argv: list[str]) -> subprocess.Popen:
        log = open(self.logs / f"{name}.log", "wb")
        p = subprocess.Popen(
            [sys.executable, "-m", *argv],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )
        self.procs.append(p)
        return p

    def client(self, security=None, workers: int = 2):
        c = distributed.Client(self.address, security=security, timeout=30)
        c.wait_for_workers(workers, timeout=60)
        return c

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=5)


@pytest.fixture
def dask_cluster(tmp_path):
    made = []

    def make(**kw) -> Cluster:
        c = Cluster(tmp_path, **kw)
        made.append(c)
        return c

    yield make
    for c in made:
        c.stop()


def test_the_monte_carlo_is_the_same_on_a_two_worker_cluster_and_on_this_machine(dask_cluster, tmp_path):
    c = dask_cluster()
    with c.client() as client:
        remote = lcv.monte_carlo("antipodal", trials=3000, seed=2, cluster=client)
        assert len(client.scheduler_info()["workers"]) == 2
        tuned = lcv.tune("antipodal", optimizer="bo", calls=12, seed=4, cluster=client, out=tmp_path / "t1")
    alone = lcv.tune("antipodal", optimizer="bo", calls=12, seed=4, out=tmp_path / "t2")
    assert [t["cost"] for t in tuned.trials] == [t["cost"] for t in alone.trials]
    here = lcv.monte_carlo("antipodal", trials=3000, seed=2)
    np.testing.assert_array_equal(remote.costs, here.costs)
    assert remote.percentiles == here.percentiles and np.array_equal(remote.best_P, here.best_P)
    # the CLI's way, through the scheduler's address
    r = run_cli(
        "montecarlo",
        "antipodal",
        "--trials",
        3000,
        "--seed",
        2,
        "--json",
        "--cluster",
        c.address,
        "--out",
        tmp_path / "mc",
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["percentiles"] == here.percentiles


def test_a_worker_killed_mid_run_loses_and_duplicates_nothing(dask_cluster):
    c = dask_cluster()
    task = lcv.task("antipodal")
    rng = np.random.default_rng(7)
    P = rng.uniform(-1, 1, (6000,) + task.preset.shape)
    from lcv.world import batch

    pos0, vel0 = (np.repeat(a, len(P), axis=0) for a in batch.spawns(task, [0]))
    here = batch.run(task, task.preset, pos0, vel0, P=P).costs
    with c.client() as client:
        out: dict = {}

        def remote() -> None:
            out["costs"] = cluster.run_rows(client, task, task.preset, pos0, vel0, P, chunk_rows=20).costs

        t = threading.Thread(target=remote)
        t.start()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not any(
            w.get("metrics", {}).get("executing", 0) or w.get("metrics", {}).get("task_counts")
            for w in client.scheduler_info()["workers"].values()
        ):
            time.sleep(0.01)
        time.sleep(0.3)  # some chunks done, most to come
        assert t.is_alive(), "the run ended before the kill"
        os.killpg(c.workers[0].pid, signal.SIGKILL)
        t.join(timeout=120)
        assert not t.is_alive()
    assert c.workers[0].poll() is not None  # it did die mid-run
    np.testing.assert_array_equal(out["costs"], here)  # every row once, in its place


def test_a_tls_scheduler_refuses_a_client_without_the_projects_certificate(dask_cluster, tmp_path):
    ids = tmp_path / "pki"
    pki.init(ids, ["r0"], hosts=("127.0.0.1",))
    c = dask_cluster(tls=ids / "world")
    with c.client(security=cluster.security(ids / "tuner")) as client:
        remote = lcv.monte_carlo("antipodal", trials=1500, seed=1, cluster=client)
    assert remote.min == lcv.monte_carlo("antipodal", trials=1500, seed=1).min
    import socket
    import ssl

    no_cert = ssl.create_default_context(cafile=str(ids / "ca.pem"))  # trusts the scheduler, shows nothing
    no_cert.check_hostname = False
    with socket.create_connection(("127.0.0.1", c.port), timeout=5) as raw:
        with pytest.raises((ssl.SSLError, ConnectionError)):
            with no_cert.wrap_socket(raw) as tls:
                tls.recv(1)  # TLS 1.3: the scheduler's refusal (certificate required) comes after the hello
    other = tmp_path / "other"
    pki.init(other, ["r0"])
    with pytest.raises((OSError, TimeoutError)):
        distributed.Client(c.address, security=cluster.security(other / "tuner"), timeout=5)
    # the CLI without an identity says what to give, before any work
    r = run_cli("montecarlo", "antipodal", "--trials", 100, "--cluster", c.address, "--out", tmp_path / "x")
    assert r.returncode == 2 and "give --cluster-identity DIR" in r.stderr, r.stderr


def test_a_tunes_trials_are_the_same_on_the_cluster_and_on_this_machine(dask_cluster, tmp_path):
    c = dask_cluster()
    common = ["tune", "antipodal", "--calls", 14, "--seed", 3, "--episodes", 1, "--no-report", "--json"]
    here = run_cli(*common, "--out", tmp_path / "here")
    there = run_cli(*common, "--cluster", c.address, "--out", tmp_path / "there")
    assert here.returncode == 0 and there.returncode == 0, here.stderr + there.stderr

    def trials(d: Path) -> list[dict]:
        return [json.loads(line) for line in (d / "trials.jsonl").read_text().splitlines()]

    a, b = trials(tmp_path / "here"), trials(tmp_path / "there")
    assert len(a) == len(b) == 14
    for x, y in zip(a, b):
        assert (x["P"], x["cost"], x["cost_terms"], x["metrics"]) == (y["P"], y["cost"], y["cost_terms"], y["metrics"])


def test_a_lost_scheduler_is_named(tmp_path):
    port = free_port()
    r = run_cli(
        "montecarlo", "antipodal", "--trials", 100, "--cluster", f"tcp://127.0.0.1:{port}", "--out", tmp_path / "x"
    )
    assert r.returncode == 1 and f"the Dask scheduler at tcp://127.0.0.1:{port} could not be reached" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_an_experiments_tunes_run_side_by_side_on_the_cluster_with_the_same_results(dask_cluster, tmp_path):
    c = dask_cluster()
    common = ["experiment", "foraging", "--seeds", 2, "--calls", 12, "--json"]
    here = run_cli(*common, "--out", tmp_path / "here", timeout=300)
    there = run_cli(*common, "--cluster", c.address, "--out", tmp_path / "there", timeout=300)
    assert here.returncode == 0 and there.returncode == 0, here.stderr + there.stderr
    a, b = json.loads(here.stdout), json.loads(there.stdout)
    assert a["held_out"] == b["held_out"] and a["tuned_on_tuning_spawns"] == b["tuned_on_tuning_spawns"]
    assert "(on the cluster)" in there.stderr

    def log(d: Path, s: int) -> list[dict]:
        lines = (d / f"bo12-warm-s{s}" / "trials.jsonl").read_text().splitlines()
        return [{k: v for k, v in json.loads(x).items() if k not in ("time", "eval_s")} for x in lines]

    for s in (0, 1):  # each tune's log is the same, but for when and how long
        assert log(tmp_path / "here", s) == log(tmp_path / "there", s)


def test_a_scheduler_lost_mid_tune_is_named_and_the_tune_resumes_losing_nothing(dask_cluster, tmp_path):
    c = dask_cluster(workers=1)
    d = tmp_path / "tune"
    argv = [
        sys.executable,
        "-m",
        "lcv",
        "tune",
        "antipodal",
        "--calls",
        "60",
        "--seed",
        "2",
        "--no-report",
        "--cluster",
        c.address,
        "--out",
        str(d),
    ]
    with open(tmp_path / "tune.err", "wb") as err:
        tune = subprocess.Popen(
            argv, stdout=subprocess.DEVNULL, stderr=err, stdin=subprocess.DEVNULL, start_new_session=True
        )
        try:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and (
                not (d / "trials.jsonl").exists() or len((d / "trials.jsonl").read_text().splitlines()) < 15
            ):
                time.sleep(0.05)
            os.killpg(c.procs[0].pid, signal.SIGKILL)  # the scheduler
            assert tune.wait(timeout=60) == 1
        finally:
            if tune.poll() is None:
                os.killpg(tune.pid, signal.SIGKILL)
    said = (tmp_path / "tune.err").read_text()
    assert said.strip().splitlines()[-1].startswith(f"lcv: the Dask scheduler at {c.address} was lost mid-run")
    assert "Traceback" not in said, said[-2000:]
    done = len((d / "trials.jsonl").read_text().splitlines())
    assert 15 <= done < 60
    r = run_cli("tune", "--resume", d, "--no-report", "--json")  # here, on this machine
    assert r.returncode == 0, r.stderr
    whole = run_cli("tune", "antipodal", "--calls", 60, "--seed", 2, "--no-report", "--json", "--out", tmp_path / "w")
    assert whole.returncode == 0, whole.stderr

    def trials(folder: Path) -> list[tuple]:
        rows = [json.loads(x) for x in (folder / "trials.jsonl").read_text().splitlines()]
        return [(t["trial"], t["P"], t["cost"]) for t in rows]

    assert trials(d) == trials(tmp_path / "w")  # every evaluation once, none lost, as if never stopped
