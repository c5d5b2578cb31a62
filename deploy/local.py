"""Launch a swarm on this machine: one world process and one process per robot.

Processes are spawned (never forked), each in its own process group; on exit or Ctrl-C every one
is sent SIGTERM, then SIGKILL after a grace period. Agents also stop by themselves when the
launcher disappears. Children's logs go to ``<out>/logs/``.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

from lcv import kernel, wire
from lcv.config import controller_to_dict
from lcv.controller import Controller
from lcv.errors import EpisodeError, TransportError, UserError
from lcv.keys import Keys, check_name
from lcv.tasks.base import Task
from lcv.transport import DEFAULT_ENDPOINT, Bus, ZenohOptions, free_endpoint, pki
from lcv.transport.pki import Identity, robot_identity
from lcv.transport.trust import claim_swarm, release_swarm, swarm_dir
from lcv.tuner.episodes import result_from_reply
from lcv.world.cli import robot_ids

GRACE_S = 3.0
PORT_ATTEMPTS = 5


class PortTaken(TransportError):
    """The world could not listen on its endpoint: another process has the port."""


def round_robin_cpus(n: int) -> list[int]:
    """A CPU for each of n lockstep agents, round robin over the CPUs this process may use; []
    where there is nothing to choose (one CPU, or a system without CPU affinity)."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    return [cpus[i % len(cpus)] for i in range(n)] if len(cpus) > 1 else []


def pick_endpoint() -> str:
    """The default endpoint if its port is free, else any free port on 127.0.0.1."""
    import socket

    host, port = DEFAULT_ENDPOINT.split("/")[1].rsplit(":", 1)
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a TIME_WAIT port is free to a listener
        try:
            s.bind((host, int(port)))
            return DEFAULT_ENDPOINT
        except OSError:
            return free_endpoint(host)


def spawn_logged(name: str, argv: list[str], log_dir: Path, python: str = sys.executable) -> subprocess.Popen:
    """``python -m ARGV`` in a process group of its own, its output appended to LOG_DIR/NAME.log."""
    log_dir.mkdir(parents=True, exist_ok=True)
    log = open(log_dir / f"{name}.log", "ab")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [python, "-m", *argv], stdin=subprocess.DEVNULL, stdout=log, stderr=log, start_new_session=True, env=env
    )
    log.close()
    return proc


def start_serving(name: str, argv: list[str], ready: Path, log_dir: Path, deadline: float) -> subprocess.Popen:
    """Start a process that writes ``ready`` once it serves (the lab in a box) and wait for that
    file; an EpisodeError with its last words if it exits first or ``deadline`` passes."""
    ready.unlink(missing_ok=True)
    proc = spawn_logged(name, [*argv, "--ready", str(ready), "--parent-pid", str(os.getpid())], log_dir)
    while not ready.exists():
        if proc.poll() is not None:
            tail = (log_dir / f"{name}.log").read_text(errors="replace").strip().splitlines()[-3:]
            raise EpisodeError(f"{name} exited with code {proc.returncode} while starting: " + " | ".join(tail))
        if time.monotonic() > deadline:
            stop_groups([proc])
            raise EpisodeError(f"{name} did not start in time; see {log_dir / (name + '.log')}")
        time.sleep(0.05)
    return proc


def stop_groups(procs: list[subprocess.Popen], grace_s: float = GRACE_S) -> None:
    """SIGTERM each process's group, then SIGKILL the groups still there after ``grace_s`` [s]."""
    for proc in procs:
        _signal_group(proc, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for proc in procs:
        try:
            proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
    for proc in procs:
        if proc.poll() is None:
            _signal_group(proc, signal.SIGKILL)
            proc.wait(timeout=5)


def _signal_group(proc: subprocess.Popen, sig) -> None:
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        pass


class LocalSwarm:
    """A world and its agents as processes on this machine (a context manager)."""

    def __init__(
        self,
        task: Task,
        swarm: str | None = None,
        ids: tuple[str, ...] | None = None,
        params: str | None = None,
        realtime: bool = False,
        world_args: tuple = (),
        agent_args: tuple = (),
        log_dir: Path | None = None,
        endpoint: str | None = None,
        say=print,
        verbose: bool = False,
        secure: bool = True,
        sidecars: tuple[tuple[str, list[str], Path], ...] = (),
        pki_dir: Path | None = None,
        start_agents: bool = True,
        agent_python: str | None = None,
        pin_agents: bool | None = None,
        claim: int | None = None,
    ):
        self.task = task
        self.swarm = check_name(swarm or f"s{uuid.uuid4().hex[:8]}", "swarm")
        self.keys = Keys(self.swarm)
        self.ids = ids or robot_ids(task.n_robots)
        self.params, self.realtime = params, realtime
        self.world_args, self.agent_args = tuple(world_args), tuple(agent_args)
        self.secure = secure
        #: throwaway identities for this run (secure by default), in the per-user state folder, or
        #: a lab's own (pki_dir, e.g. deployed agents hold theirs): used as it is, never removed
        self.own_pki = pki_dir is not None
        self.pki: Path | None = pki_dir if pki_dir is not None else (swarm_dir(self.swarm) / "pki" if secure else None)
        #: False: the agents run elsewhere (deployed to robot computers); wait for them all the same
        self.start_agents = start_agents
        #: the interpreter the agents run on (default: this one; a robot's venv, to measure one)
        self.agent_python = agent_python or sys.executable
        #: the CPU each agent this launcher starts runs on, or none. pin_agents None: in lockstep,
        #: where an agent kept on one core with its zenoh threads wakes and answers faster
        #: (bench/bench_distributed.py measures both); not in real time, where a robot late for its
        #: period is better off on whichever core is free (more late commands when pinned)
        pin = (not realtime if pin_agents is None else pin_agents) and start_agents
        self.agent_cpu = dict(zip(self.ids, round_robin_cpus(len(self.ids)))) if pin else {}
        endpoint = endpoint or pick_endpoint()
        self.endpoint = endpoint.replace("tcp/", "tls/", 1) if secure else endpoint
        self._temp_logs = log_dir is None  # removed after a clean stop, kept after a failure
        self.log_dir = Path(log_dir) if log_dir else Path(tempfile.mkdtemp(prefix="lcv-logs-"))
        self.say, self.verbose = say, verbose
        #: processes started before the world, each with the file it writes once it serves
        #: (the lab in a box: the world's mocap client must find its server)
        self.sidecars = tuple(sidecars)
        self.procs: dict[str, subprocess.Popen] = {}
        self.bus: Bus | None = None
        self._alive: dict[str, set[str]] = {}
        #: this launcher's hold on the swarm's name on this machine (claim_swarm), while it runs
        self._claim: int | None = None
        #: a hold its caller took for several launches (a lab tune: its name, its identities and
        #: an e-stop latched between two launches stay): this launch neither takes nor returns it
        self._held = claim

    # --- processes --------------------------------------------------------------------------------
    def _spawn(self, name: str, argv: list[str], python: str = sys.executable) -> subprocess.Popen:
        proc = spawn_logged(name, argv, self.log_dir, python)
        self.procs[name] = proc
        return proc

    def world_argv(self) -> list[str]:
        argv = [
            "lcv.world",
            "--swarm",
            self.swarm,
            "--task",
            self.task.id,
            *self.task.scenario.argv(),
            "--ids",
            ",".join(self.ids),
            "--listen",
            self.endpoint,
            "--parent-pid",
            str(os.getpid()),
            *self._trust("world"),
            *self.world_args,
        ]
        if self.realtime:
            argv.append("--realtime")
        return argv + (["-v"] if self.verbose else [])

    def agent_argv(self, rid: str) -> list[str]:
        argv = [
            "lcv.agent",
            "--swarm",
            self.swarm,
            "--id",
            rid,
            "--task",
            self.task.id,
            *self.task.scenario.argv(),
            "--connect",
            self.endpoint,
            "--parent-pid",
            str(os.getpid()),
            *self._trust(robot_identity(rid)),
            *self.agent_args,
        ]
        if rid in self.agent_cpu:
            argv += ["--cpu", str(self.agent_cpu[rid])]
        if self.params:
            argv += ["--params", str(self.params)]
        return argv + (["-v"] if self.verbose else [])

    def _trust(self, identity: str) -> list[str]:
        return ["--identity", str(self.pki / identity)] if self.pki is not None else ["--insecure"]

    def options(self, role: str = "operator") -> ZenohOptions:
        """How a client of ``role`` (operator, tuner, observer, robot-<id>) joins this swarm."""
        identity = Identity.load(self.pki / role) if self.pki is not None else None
        return ZenohOptions(mode="client", connect=(self.endpoint,), identity=identity)

    def start_agent(self, rid: str) -> subprocess.Popen:
        """Start (or restart) the agent process of robot ``rid``."""
        old = self.procs.get(rid)
        if old is not None and old.poll() is None:
            raise UserError(f"robot {rid} is already running (pid {old.pid})")
        return self._spawn(rid, self.agent_argv(rid), python=self.agent_python)

    def kill(self, name: str, sig=signal.SIGKILL) -> None:
        """Send a signal to one process's group (tests use this to kill a robot)."""
        _signal_group(self.procs[name], sig)

    def start(self, timeout_s: float = 60.0) -> LocalSwarm:
        t0 = time.monotonic()
        if self._held is None:
            self._claim = claim_swarm(self.swarm)  # empties what a dead launcher of this name left
        if self.pki is not None and not self.own_pki:
            pki.init(self.pki, self.ids)  # throwaway identities, made afresh for every launch
        for name, argv, ready in self.sidecars:
            self._start_sidecar(name, argv, ready, deadline=t0 + timeout_s)
        for _ in range(PORT_ATTEMPTS):
            self._spawn("world", self.world_argv())
            try:
                self.bus = self._connect(deadline=t0 + timeout_s)
                break
            except PortTaken:  # another launch took the port between our check and the world's bind
                scheme = self.endpoint.split("/", 1)[0]
                self.endpoint = free_endpoint(scheme=scheme)
                self.say(f"swarm {self.swarm}: that port was taken; retrying on {self.endpoint}")
        else:
            raise EpisodeError(f"swarm {self.swarm}: no free port after {PORT_ATTEMPTS} attempts")
        placed = (
            f"agents kept on one CPU each, round robin over {len(set(self.agent_cpu.values()))} "
            "(--no-pin leaves them free)"
            if self.agent_cpu
            else ""
        )
        self.say(
            f"swarm {self.swarm}: world on {self.endpoint}, {len(self.ids)} robots "
            f"({self.task.id}); {'mutual TLS' if self.secure else 'INSECURE (plain TCP)'}; "
            f"{placed + '; ' if placed else ''}logs in {self.log_dir}"
        )
        self.bus.watch_alive(self.keys.all_alive(), self._on_alive)
        if self.start_agents:
            kernel.library()  # the agents load this machine's build of the C law (none: lcv.lean)
            for rid in self.ids:
                self.start_agent(rid)
        else:
            self.say(f"swarm {self.swarm}: waiting for the deployed agents of {', '.join(self.ids)} ...")
        self.wait_alive(["world", *self.ids], deadline=t0 + timeout_s)
        self.say(f"swarm {self.swarm}: all {len(self.ids)} robots up in {time.monotonic() - t0:.1f} s")
        return self

    def _start_sidecar(self, name: str, argv: list[str], ready: Path, deadline: float) -> None:
        self.procs[name] = start_serving(name, argv, ready, self.log_dir, deadline)
        self.say(f"swarm {self.swarm}: {name} up")

    def _connect(self, deadline: float) -> Bus:
        """Open a client session to the world's router (retrying while it starts)."""
        opts = self.options("operator")
        while True:
            self._check_world()
            try:
                return Bus(opts)
            except Exception as e:  # zenoh raises ZError until the router listens
                if time.monotonic() > deadline:
                    raise EpisodeError(f"cannot reach the world at {self.endpoint}: {e}") from None
                time.sleep(0.1)

    def _check_world(self) -> None:
        w = self.procs.get("world")
        if w is not None and w.poll() is not None:
            text = (self.log_dir / "world.log").read_text(errors="replace")
            tail = text.strip().splitlines()[-3:]
            if "in use" in text and self.bus is None:
                (self.log_dir / "world.log").rename(self.log_dir / f"world.port-taken.{w.pid}.log")
                raise PortTaken(self.endpoint)
            raise EpisodeError(f"the world process exited with code {w.returncode}: " + " | ".join(tail))

    def _on_alive(self, key: str, alive: bool) -> None:
        parsed = self.keys.parse_alive(key)
        if parsed:
            _, rid, inst = parsed
            s = self._alive.setdefault(rid, set())
            (s.add if alive else s.discard)(inst)

    @property
    def client(self) -> Bus:
        """The launcher's own session with the swarm (once started)."""
        if self.bus is None:
            raise EpisodeError(f"swarm {self.swarm} is not started")
        return self.bus

    def is_alive(self, rid: str) -> bool:
        return bool(self._alive.get(rid))

    def wait_alive(self, names, deadline: float) -> None:
        names = list(names)
        last = -1
        while True:
            up = sum(self.is_alive(n) for n in names)
            if up != last and len(names) > 8 and (up == len(names) or sys.stdout.isatty()):
                self.say(f"  {up}/{len(names)} processes up", end="\r" if up < len(names) else "\n")
                last = up
            if up == len(names):
                return
            self._check_world()
            for n in names:
                p = self.procs.get(n)
                if p is not None and p.poll() is not None:
                    raise EpisodeError(
                        f"process {n} exited with code {p.returncode} while starting; see {self.log_dir / (n + '.log')}"
                    )
            if time.monotonic() > deadline:
                missing = [n for n in names if not self.is_alive(n)]
                raise EpisodeError(f"not up in time: {', '.join(missing[:10])}")
            time.sleep(0.05)

    def stop(self) -> None:
        """SIGTERM every process group, then SIGKILL what is left after the grace period."""
        if self.bus is not None:
            try:
                self.bus.close()
            finally:
                self.bus = None
        sidecars = {name for name, _, _ in self.sidecars}
        # the swarm first (its drivers send zero on the way out), then what plays the lab
        stop_groups([p for n, p in self.procs.items() if n not in sidecars])
        stop_groups([p for n, p in self.procs.items() if n in sidecars])
        if self._claim is not None:  # never another launcher's: only the folder this one holds
            release_swarm(self.swarm, self._claim)  # the registry entry, throwaway keys
            self._claim = None

    def __enter__(self):
        try:
            return self.start()
        except BaseException:
            self.stop()
            raise

    def __exit__(self, exc_type, exc, tb):
        self.stop()
        if self._temp_logs and exc_type is None:
            shutil.rmtree(self.log_dir, ignore_errors=True)

    # --- lockstep episodes ------------------------------------------------------------------------
    def run_episode(
        self,
        order: str = "sequential",
        seed: int = 0,
        steps: int | None = None,
        controller: Controller | None = None,
        switches=(),
        timeout_s: float = 600.0,
    ) -> wire.RunReply:
        """Ask the world to run one lockstep episode through the robot processes."""
        req = wire.RunRequest(
            task=self.task.id,
            order=order,
            seed=seed,
            steps=steps,
            controller=None if controller is None else controller_to_dict(controller),
            timeout_s=timeout_s,
            switches=tuple((int(k), controller_to_dict(c)) for k, c in switches),
        )
        replies = self.client.query(self.keys.run, wire.encode(req), timeout_s=timeout_s)
        for key, payload, err in replies:
            if payload is None:
                raise EpisodeError(f"the world answered with an error: {err}")
            return wire.decode(payload, key, wire.RunReply)
        self._check_world()
        raise EpisodeError(f"the world did not answer the episode request within {timeout_s:g} s")


def distributed_episode(
    task: Task,
    controller: Controller,
    order: str = "sequential",
    seed: int = 0,
    steps: int | None = None,
    quiet: bool = False,
    log_dir: Path | None = None,
    pin_agents: bool | None = None,
):
    """One lockstep episode through a freshly launched local swarm."""
    say = (lambda *a, **k: None) if quiet else (lambda *a, **k: print(*a, file=sys.stderr, **k))
    with LocalSwarm(task, say=say, log_dir=log_dir, pin_agents=pin_agents) as swarm:
        say(f"swarm {swarm.swarm}: running one {order} lockstep episode...")
        reply = swarm.run_episode(order=order, seed=seed, steps=steps, controller=controller)
    return result_from_reply(task, controller, reply, order, seed)
