"""Lockstep episodes through real robot processes.

The world is the simulator's clock and sensor: for tick k it sends the robots whose turn it is
the snapshot they sense (``Tick``), waits for every one of their ``Command`` messages for tick k,
then integrates ``x += v dt``. The update order is the batch engine's (``world.tick.update_levels``):
synchronous is one group per tick, sequential is robot after robot, with robots that cannot sense
each other within the tick grouped together. So the trajectory equals the batch engine's to
round-off. A robot whose liveliness token goes away, that answers with an error, or that stays
silent past the tick timeout fails the episode with its id; nothing is ever taken as a zero.
"""

from __future__ import annotations

import logging
import queue
import time
import uuid

import numpy as np

from lcv import wire
from lcv.config import controller_from_dict, controller_to_dict
from lcv.errors import EpisodeError, LcvError
from lcv.keys import Keys
from lcv.tasks.base import Task
from lcv.transport import Bus, WarnOnce, decode_or_warn

from .batch import spawns
from .tick import WorldState, run_levels

log = logging.getLogger("lcv.world")


class RobotFailure(EpisodeError):
    def __init__(self, robot: str, message: str):
        super().__init__(message)
        self.robot = robot


class LockstepWorld:
    """Runs lockstep episodes of ``task`` with the robots ``ids`` over ``bus``."""

    def __init__(
        self,
        bus: Bus,
        swarm: str,
        task: Task,
        ids: tuple[str, ...],
        tick_timeout_s: float = 2.0,
        ready_timeout_s: float = 10.0,
    ):
        if len(ids) != task.n_robots:
            raise LcvError(f"task {task.id} has {task.n_robots} robots, got {len(ids)} ids")
        self.bus, self.keys, self.task, self.ids = bus, Keys(swarm), task, tuple(ids)
        self.tick_timeout_s, self.ready_timeout_s = tick_timeout_s, ready_timeout_s
        self.index = {rid: i for i, rid in enumerate(self.ids)}
        self.alive: dict[str, set[str]] = {rid: set() for rid in self.ids}
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self._warn_once = WarnOnce(log)
        self.version = 0
        self._last_version = [-1] * len(self.ids)  # parameter version of each robot's last command
        bus.subscribe(self.keys.all_cmd_vel(), lambda k, p: self.inbox.put(("msg", k, p)))
        bus.subscribe(self.keys.all_ready(), lambda k, p: self.inbox.put(("msg", k, p)))
        bus.subscribe(self.keys.all_acks(), lambda k, p: self.inbox.put(("msg", k, p)))
        bus.watch_alive(self.keys.all_alive("robot"), self._on_alive)

    def _on_alive(self, key: str, alive: bool) -> None:
        parsed = self.keys.parse_alive(key)
        if parsed is None or parsed[1] not in self.alive:
            return
        _, rid, instance = parsed
        (self.alive[rid].add if alive else self.alive[rid].discard)(instance)
        self.inbox.put(("alive", rid, alive))

    def missing(self) -> list[str]:
        return [rid for rid in self.ids if not self.alive[rid]]

    # --- messages ---------------------------------------------------------------------------------
    def _next(self, deadline: float, waiting_for: set[str], what: str):
        """The next decoded robot message, or RobotFailure if a robot we wait for died or the
        deadline passed. Malformed messages are logged once per key and dropped."""
        while True:
            timeout = deadline - time.monotonic()
            if timeout <= 0:
                rid = min(waiting_for, key=lambda r: self.index[r])
                raise RobotFailure(
                    rid, f"robot {rid} did not answer {what} within {self.tick_timeout_s:g} s (silent or too slow)"
                )
            try:
                kind, a, b = self.inbox.get(timeout=timeout)
            except queue.Empty:
                continue
            if kind == "alive":
                if not b and a in waiting_for | set(self.ids) and not self.alive[a]:
                    raise RobotFailure(a, f"robot {a} died during {what} (liveliness token lost)")
                continue
            msg = decode_or_warn(b, a, (wire.Command, wire.Ready, wire.Ack), self._warn_once)
            if msg is None:
                continue
            if not self.keys.speaks_for(a, msg.id):
                self._warn_once(f"{a}:id", f"{a}: dropped a {msg.TYPE} that speaks for robot {msg.id!r}")
                continue
            return msg

    # --- one episode ------------------------------------------------------------------------------
    def run(self, req: wire.RunRequest) -> wire.RunReply:
        t0 = time.perf_counter()
        try:
            pos, vel, env, terms, versions, clamped = self._run(req)
        except RobotFailure as f:
            log.warning("episode failed: %s", f)
            return wire.RunReply.failed(str(f), f.robot, time.perf_counter() - t0)
        except LcvError as e:
            return wire.RunReply.failed(str(e), None, time.perf_counter() - t0)
        for j in np.flatnonzero(clamped):
            log.warning(
                "robot %s: %d commands above the top speed %g m/s were slowed to it",
                self.ids[j],
                clamped[j],
                self.task.max_speed_mps,
            )
        return wire.RunReply(
            ok=True,
            error=None,
            robot=None,
            pos=pos,
            vel=vel,
            env=env,
            terms=terms,
            wall_s=time.perf_counter() - t0,
            versions=versions,
            clamped=tuple(int(c) for c in clamped),
        )

    def _run(self, req: wire.RunRequest):
        task = self.task
        if req.task not in (task.id, task.name):
            raise LcvError(f"this world runs {task.id}, not {req.task}")
        if req.order not in ("sequential", "synchronous"):
            raise LcvError(f"unknown order {req.order!r}")
        controller = (
            controller_from_dict(req.controller, base=task.preset, where="run request")
            if req.controller is not None
            else task.preset
        )
        task.check_controller(controller, "run request")
        switches = [
            (
                int(k),
                task.check_controller(
                    controller_from_dict(d, base=controller, where=f"switch at tick {k}"), f"switch at tick {k}"
                ),
            )
            for k, d in req.switches
        ]
        dead = self.missing()
        if dead:
            raise RobotFailure(dead[0], f"robot {dead[0]} is not alive (no liveliness token)")
        self.version += 1
        episode = uuid.uuid4().hex[:12]
        steps = task.steps if req.steps is None else req.steps
        self.bus.put(
            self.keys.episode,
            wire.encode(
                wire.Episode(
                    episode=episode,
                    task=task.id,
                    order=req.order,
                    steps=steps,
                    ids=self.ids,
                    controller=req.controller,
                    version=self.version,
                    realtime=False,
                    rate_hz=1.0 / task.dt_s,
                    scenario=task.scenario.to_json(),
                )
            ),
        )
        self._await_ready(episode)
        for k, c in switches:
            self.version += 1
            self._schedule(self.version, controller_to_dict(c), k)
        return self._ticks(req, episode, controller, steps)

    def _await_ready(self, episode: str) -> None:
        waiting = set(self.ids)
        deadline = time.monotonic() + self.ready_timeout_s
        while waiting:
            msg = self._next(deadline, waiting, "the episode announcement")
            if isinstance(msg, wire.Ready) and msg.episode == episode and msg.id in waiting:
                if msg.error:
                    raise RobotFailure(msg.id, f"robot {msg.id} rejected the episode: {msg.error}")
                waiting.discard(msg.id)

    def _schedule(self, version: int, table: dict, tick: int) -> None:
        """Send a parameter update for tick ``tick`` to every robot; wait until all scheduled it."""
        update = wire.ParamsUpdate(version=version, controller=table, at_tick=tick)
        self.bus.put(self.keys.params, wire.encode(update))
        waiting = set(self.ids)
        deadline = time.monotonic() + self.ready_timeout_s
        while waiting:
            msg = self._next(deadline, waiting, f"parameter update v{version}")
            if isinstance(msg, wire.Ack) and msg.version == version and msg.id in waiting:
                if msg.state == "rejected":
                    raise RobotFailure(msg.id, f"robot {msg.id} rejected update v{version}: {msg.reason}")
                waiting.discard(msg.id)

    def _ticks(self, req: wire.RunRequest, episode: str, controller, steps: int):
        ids, N = self.ids, len(self.ids)
        state = WorldState(self.task, *spawns(self.task, [req.seed]), record=True)
        running = [-1] * N
        versions: list[tuple[int, int, int]] = []
        give_up = time.monotonic() + req.timeout_s
        for tick in range(steps):
            if time.monotonic() > give_up:  # the requester has stopped waiting for the answer
                raise LcvError(f"episode exceeded its time budget of {req.timeout_s:g} s at tick {tick}")

            def command(J, tick=tick):
                robots = None if len(J) == N else tuple(ids[j] for j in J)
                tick_msg = wire.encode(
                    wire.Tick(
                        episode=episode,
                        tick=tick,
                        robots=robots,
                        pos=state.pos[0],
                        vel=state.vel[0],
                        env={k: v[0] for k, v in state.env.items()},
                    )
                )
                if robots is None:
                    self.bus.put(self.keys.tick, tick_msg)
                else:
                    for rid in robots:
                        self.bus.put(self.keys.robot_tick(rid), tick_msg)
                state.score()  # the last tick's cost and record, while the robots compute
                v = self._collect(episode, tick, J)
                for j in J:
                    if self._last_version[j] != running[j]:
                        running[j] = self._last_version[j]
                        versions.append((tick, int(j), running[j]))
                return v[None]

            run_levels(state, req.order, command, defer_score=True)
        rec = state.recorded()
        return (
            rec["pos"][:, 0],
            rec["vel"][:, 0],
            {k: v[:, 0] for k, v in rec["env"].items()},
            {k: [float(x) for x in v[:, 0]] for k, v in rec["terms"].items()},
            tuple(versions),
            state.clamped[0],
        )

    def _collect(self, episode: str, tick: int, J: np.ndarray) -> np.ndarray:
        """Commands (len(J), 2) of robots J for this tick, in J's order."""
        want = {self.ids[j] for j in J}
        got: dict[str, wire.Command] = {}
        deadline = time.monotonic() + self.tick_timeout_s
        while want:
            msg = self._next(deadline, want, f"tick {tick}")
            if isinstance(msg, wire.Command) and msg.episode == episode and msg.tick == tick and msg.id in want:
                got[msg.id] = msg
                want.discard(msg.id)
        for rid, msg in got.items():
            self._last_version[self.index[rid]] = msg.version
        return np.array([got[self.ids[j]].vel for j in J], dtype=float)
