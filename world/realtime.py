"""Real-time episodes: the world streams poses at a fixed rate, robots run on their own.

Each tick (period 1/rate): apply each robot's latest command (held between updates; zero when it
is older than ``cmd_timeout_s`` or while the e-stop is engaged), advance the pose source, end the
tick (``world.tick``: environment, cost, record), publish every robot's pose on
``world/<id>/pose`` (stamp = tick) and the environment.

The pose source is pluggable: ``SimKinematics`` integrates the commands with the world's own
``move`` (simulation); a motion-capture source ``observe``s measured poses instead.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from lcv import wire
from lcv.errors import EpisodeError
from lcv.keys import Keys
from lcv.tasks.base import Task
from lcv.transport import Bus, StopFlag, WarnOnce, decode_or_warn

from .tick import SPEED_SLACK, WorldState

log = logging.getLogger("lcv.world")
#: a robot that moved less than this between two checks (0.3 s apart) is still [m]
STILL_M = 0.005


class PoseSource(Protocol):
    """Where poses come from. step(state, commands (N, 2) [m/s], dt [s]) moves or observes the
    robots of ``state`` (a WorldState with L = 1) for one tick."""

    def step(self, state: WorldState, commands: np.ndarray, dt: float) -> None: ...


class SimKinematics:
    """Holonomic kinematics x += v dt (the world's own ``move``, top speed enforced)."""

    def step(self, state: WorldState, commands: np.ndarray, dt: float) -> None:
        state.move(np.arange(commands.shape[0]), commands[None])


@dataclass
class RealtimeRecord:
    """What a real-time run recorded beyond the WorldState: versions: (tick, robot index,
    version) at each change; late: commands older than one tick when applied, per robot;
    stale: ticks a robot was held at zero for a stale command; waiting: ticks at zero before its
    first command for a pose (it is starting); overruns; wall_s."""

    state: WorldState
    versions: list = field(default_factory=list)
    late: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    stale: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    waiting: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    overruns: int = 0
    wall_s: float = 0.0
    rejected: dict = field(default_factory=dict)
    interventions: dict = field(default_factory=dict)  # robot -> {reason: count}, from the robots
    lost: dict = field(default_factory=dict)  # robot -> [(run time [s], tick)] of each loss
    rejoined: dict = field(default_factory=dict)
    pose_rejected: dict = field(default_factory=dict)  # robot -> {reason: ticks} (motion capture)
    #: every e-stop: engaged_at_s, released_at_s (None: held to the end), held_s [s of run time],
    #: first_tick and last_tick held, reason (who, as the operator's command says), released_by
    estops: list = field(default_factory=list)


def estop_intervals(marks, end_s: float, end_tick: int) -> list[dict]:
    """Each engage-to-release of the e-stop from the marks (run time [s], tick, engaged, reason)
    in order; one still engaged at the end is held to ``end_s`` (released_at_s None)."""
    out: list[dict] = []
    for t_s, tick, engaged, reason in marks:
        if engaged:
            out.append({"engaged_at_s": round(max(t_s, 0.0), 3), "first_tick": tick + 1, "reason": reason})
        elif out and "held_s" not in out[-1]:
            out[-1].update(released_at_s=round(t_s, 3), last_tick=tick, released_by=reason)
            out[-1]["held_s"] = round(t_s - out[-1]["engaged_at_s"], 3)
    for e in out:
        if "held_s" not in e:
            e.update(
                released_at_s=None, last_tick=end_tick, released_by=None, held_s=round(end_s - e["engaged_at_s"], 3)
            )
    return out


class RealtimeWorld:
    def __init__(
        self,
        bus: Bus,
        swarm: str,
        task: Task,
        ids: tuple[str, ...],
        state: WorldState,
        rate_hz: float,
        source: PoseSource | None = None,
        cmd_timeout_s: float = 0.5,
        sensing: str = "robots",
    ):
        if sensing not in wire.SENSING:
            raise ValueError(f"sensing {sensing!r}: choose one of {wire.SENSING}")
        #: "robots": each robot is sent its own pose and hears its neighbours' (the default);
        #: "world": every pose goes out in one Snapshot per tick (wire.Episode)
        self.sensing = sensing
        self.bus, self.keys, self.task, self.ids = bus, Keys(swarm), task, tuple(ids)
        self.state, self.rate_hz, self.cmd_timeout_s = state, rate_hz, cmd_timeout_s
        self.source = source or SimKinematics()
        self.index = {rid: i for i, rid in enumerate(self.ids)}
        self._latest: dict[str, tuple[wire.Command, float]] = {}
        self.rejected: dict[str, int] = {}  # key -> commands dropped (forged id, too fast)
        self._lock = threading.Lock()
        self._warn_once = WarnOnce(log)
        self.estop = False
        self._estop_marks: list[tuple[float, int, bool, str]] = []  # (run time [s], tick, engaged, reason)
        self.episode = uuid.uuid4().hex[:12]
        self.ready: set[str] = set()
        self._alive: dict[str, set[str]] = {rid: set() for rid in self.ids}
        self._t0: float | None = None  # when the run started (monotonic)
        self._tick = 0
        #: a command for a pose this many ticks old is dropped: its time is past (cmd_timeout_s)
        self.max_age_ticks = max(1, math.ceil(cmd_timeout_s * rate_hz))
        self.lost: dict[str, list[tuple[float, int]]] = {}  # robot -> [(run time [s], tick)] of each loss
        self.rejoined: dict[str, list[tuple[float, int]]] = {}
        self._events: list[tuple[str, float, dict]] = []  # (kind, run time [s], fields) not yet handed on
        self.status_queries: queue.SimpleQueue = queue.SimpleQueue()
        # callbacks last: they may fire at once
        bus.subscribe(self.keys.all_cmd_vel(), self._on_command)
        bus.subscribe(self.keys.estop, self._on_estop)
        bus.subscribe(self.keys.all_ready(), self._on_ready)
        bus.serve(self.keys.world_state, self.status_queries)
        bus.watch_alive(self.keys.all_alive("robot"), self._on_alive)

    def _on_alive(self, key: str, alive: bool) -> None:
        """A robot's liveliness token came or went: a death (or a rejoin) is logged with its id and
        time and counted in the result, never silent."""
        parsed = self.keys.parse_alive(key)
        if parsed is None or parsed[1] not in self._alive:
            return
        _, rid, instance = parsed
        with self._lock:
            was = bool(self._alive[rid])
            (self._alive[rid].add if alive else self._alive[rid].discard)(instance)
            now = bool(self._alive[rid])
            if self._t0 is None or was == now or (now and rid not in self.lost):
                return  # before the run, no change, or back from a loss the run never saw
            at = (round(time.monotonic() - self._t0, 3), self._tick)
            (self.rejoined if now else self.lost).setdefault(rid, []).append(at)
            self._events.append(("rejoined" if now else "lost", at[0], {"robot": rid, "tick": at[1]}))
        if now:
            log.warning("robot %s rejoined at %.1f s (tick %d)", rid, *at)
        else:
            log.warning("robot %s LOST at %.1f s (tick %d): its liveliness token is gone", rid, *at)

    def _on_ready(self, key: str, payload: bytes) -> None:
        r = decode_or_warn(payload, key, wire.Ready, self._warn_once)
        if r is not None and r.episode == self.episode and r.error is None and self.keys.speaks_for(key, r.id):
            self.ready.add(r.id)

    def wait_for_robots(self, stop: StopFlag, timeout_s: float, start_within_m: float | None = None) -> list[str]:
        """Announce the episode until every robot is ready (or timeout); the ids still missing.
        Robots that join later are welcome: real time does not need everyone. With
        ``start_within_m`` (measured poses), every robot must also be that close to its start (the
        world's initial pose) and still: moved less than STILL_M since the check before."""
        deadline = time.monotonic() + timeout_s
        unposed: list[str] = []
        away: list[str] = []
        before: dict[str, np.ndarray] = {}
        while not stop.is_set() and time.monotonic() < deadline:
            self.announce()
            self._answer_status(None)
            unposed = self.source.ready() if hasattr(self.source, "ready") else []
            if not unposed and start_within_m is not None:
                away, before = self._away_from_start(start_within_m, before)
            if self.ready >= set(self.ids) and not unposed and not away:
                return []
            stop.wait(0.3)
        if unposed:  # real robots: no episode starts until every robot has a fresh, plausible pose
            raise EpisodeError(
                f"no fresh, plausible pose after {timeout_s:g} s for {', '.join(unposed)} (is each rigid body tracked?)"
            )
        if away:
            raise EpisodeError(f"not at the start after {timeout_s:g} s: {'; '.join(away)}")
        missing = [r for r in self.ids if r not in self.ready]
        if missing:
            log.warning("starting without %s (not ready after %.0f s)", ", ".join(missing), timeout_s)
        return missing

    def _away_from_start(
        self, within_m: float, before: dict[str, np.ndarray]
    ) -> tuple[list[str], dict[str, np.ndarray]]:
        """Robots whose measured pose is farther than ``within_m`` from their start or that moved
        STILL_M or more since ``before`` (the poses of the last check), each with why; and the
        poses now. A pose source without measured poses has every robot where it starts."""
        where = getattr(self.source, "position", None)
        if where is None:
            return [], before
        away, now = [], {}
        for i, rid in enumerate(self.ids):
            pos, start = where(rid), self.state.pos[0, i]
            if pos is None:
                away.append(f"{rid} has no pose")
                continue
            now[rid] = pos
            off = float(np.hypot(*(pos - start)))
            if off > within_m:
                away.append(f"{rid} is {off:.3f} m from its start ({start[0]:g}, {start[1]:g}), allowed {within_m:g} m")
            elif rid not in before or float(np.hypot(*(pos - before[rid]))) >= STILL_M:
                away.append(f"{rid} is moving")
        return away, now

    def _on_command(self, key: str, payload: bytes) -> None:
        """A robot's latest command, if it is one: from the robot its key names, of this episode,
        no faster than the task's top speed (anything else is dropped, logged once, counted)."""
        cmd = decode_or_warn(payload, key, wire.Command, self._warn_once)
        if cmd is None or not cmd.realtime or cmd.episode != self.episode:
            return
        why = None
        if not self.keys.speaks_for(key, cmd.id) or cmd.id not in self.index:
            why = f"speaks for robot {cmd.id!r}"
        elif math.hypot(*cmd.vel) > self.task.max_speed_mps * (1 + SPEED_SLACK):
            why = f"asks for {math.hypot(*cmd.vel):.3g} m/s, above the top speed {self.task.max_speed_mps:g} m/s"
        elif cmd.tick >= 0 and cmd.tick < self._tick - self.max_age_ticks:
            why = f"is for tick {cmd.tick}, older than the command timeout at tick {self._tick} (replayed or held up)"
        elif cmd.tick >= 0 and cmd.tick < self._latest.get(cmd.id, (cmd, 0.0))[0].tick:
            why = f"is for tick {cmd.tick}, older than the command already held (replayed)"
        if why is not None:
            self._warn_once(key + why[:12], f"{key}: dropped a command that {why}")
            with self._lock:
                self.rejected[key] = self.rejected.get(key, 0) + 1
            return
        with self._lock:
            self._latest[cmd.id] = (cmd, time.monotonic())

    def _on_estop(self, key: str, payload: bytes) -> None:
        e = decode_or_warn(payload, key, wire.Estop, self._warn_once)
        if e is None:
            return
        self.set_estop(e.engaged, e.reason)

    def set_estop(self, engaged: bool, reason: str) -> None:
        """Hold every robot at zero (engaged) or let them go; a change is logged, recorded as an
        event and kept for the result (``RealtimeRecord.estops``)."""
        with self._lock:
            changed = engaged != self.estop
            self.estop = engaged
            if changed:
                t_s = time.monotonic() - self._t0 if self._t0 is not None else 0.0
                self._estop_marks.append((t_s, self._tick, engaged, reason))
                self._events.append(("estop", t_s, {"engaged": engaged, "reason": reason, "tick": self._tick}))
        if changed:
            log.warning("e-stop %s: %s", "ENGAGED" if engaged else "released", reason)

    def _answer_status(self, rec: RealtimeRecord | None) -> None:
        """Reply to every waiting ``world/state`` query (from the main loop, never a callback)."""
        while True:
            try:
                q = self.status_queries.get_nowait()
            except queue.Empty:
                return
            try:
                q.reply(self.keys.world_state, wire.encode(self.status(rec)))
            finally:
                q.drop()

    def at_goals(self) -> np.ndarray | None:
        """(N,) bool: each robot within the task's goal tolerance, its pose as the world has it
        (simulated or measured); None for a task without goals."""
        goals, tol = self.task.goals, self.task.goal_tolerance_m
        if goals is None or tol is None:
            return None
        return np.hypot(*(self.state.pos[0] - goals).T) <= tol

    def at_goals_and_still(self, commands: np.ndarray) -> bool:
        """Every robot at its goal and commanded to rest this tick (commands (N, 2) [m/s])."""
        at = self.at_goals()
        return at is not None and bool(at.all()) and not np.any(commands)

    def status(self, rec: RealtimeRecord | None) -> wire.WorldStatus:
        now = time.monotonic()
        with self._lock:
            latest = dict(self._latest)
            alive = {rid: bool(s) for rid, s in self._alive.items()}
            lost = {rid: len(v) for rid, v in self.lost.items()}
            rejected = dict(self.rejected)
        robots = {}
        at_goal = self.at_goals()
        for i, rid in enumerate(self.ids):
            cmd = latest.get(rid)
            robots[rid] = {
                "alive": alive[rid],
                "command_age_s": round(now - cmd[1], 3) if cmd else -1.0,
                "held": cmd is not None and now - cmd[1] > self.cmd_timeout_s,  # at zero: its command is stale
                "speed_mps": round(float(np.hypot(*self.state.vel[0, i])), 4),
                "late": int(rec.late[i]) if rec is not None else 0,
                "stale": int(rec.stale[i]) if rec is not None else 0,
                "rejected": int(rejected.get(self.keys.cmd_vel(rid), 0)),
                "lost": lost.get(rid, 0),
                **({"at_goal": bool(at_goal[i])} if at_goal is not None else {}),
            }
        return wire.WorldStatus(
            task=self.task.id,
            tick=self._tick,
            rate_hz=self.rate_hz,
            elapsed_s=round(now - self._t0, 3) if self._t0 is not None else 0.0,
            overruns=rec.overruns if rec is not None else 0,
            estop=self.estop,
            robots=robots,
        )

    def announce(self) -> None:
        self.bus.put(
            self.keys.episode,
            wire.encode(
                wire.Episode(
                    episode=self.episode,
                    task=self.task.id,
                    order="realtime",
                    steps=-1,
                    ids=self.ids,
                    controller=None,
                    version=0,
                    realtime=True,
                    rate_hz=self.rate_hz,
                    scenario=self.task.scenario.to_json(),
                    sensing=self.sensing,
                    pos=self.state.pos[0] if self.sensing == "robots" else None,
                )
            ),
        )

    def run(
        self,
        stop: StopFlag,
        duration_s: float | None,
        progress=None,
        record=None,
        event=None,
        until_done_s: float | None = None,
    ) -> RealtimeRecord:
        """Until stopped or ``duration_s``; with ``until_done_s``, also once every robot has been at
        its goal (the task's tolerance) and still for that long [s] (a lab episode ends when the swap
        is done). record(tick, t_s, state, terms): called after every tick (and once for the
        start), e.g. to stream the run to disk. event(kind, t_s, **fields): each event as it
        happens, from this loop: "version" (robot, version, tick: a robot's first command of a
        parameter version), "lost" and "rejoined" (robot, tick), "done" (tick)."""
        N, dt = len(self.ids), 1.0 / self.rate_hz
        state = self.state
        rec = RealtimeRecord(state=state, late=np.zeros(N, int), stale=np.zeros(N, int), waiting=np.zeros(N, int))
        running = [-1] * N
        tick = 0
        done_since: float | None = None  # since when every robot is at its goal and still
        self._publish(tick)
        if record is not None:
            record(tick, 0.0, state, {})
        t0 = time.monotonic()  # the clock starts once the start is out (a busy router can hold it up)
        with self._lock:
            self._t0 = t0
        next_tick, next_announce = t0 + dt, t0  # tick k at k dt: a whole period to answer each pose
        while not stop.is_set():
            now = time.monotonic()
            if duration_s is not None and now - t0 >= duration_s:
                break
            if until_done_s is not None and done_since is not None and now - done_since >= until_done_s:
                log.info(
                    "every robot at its goal and still for %g s: the episode is done at tick %d", until_done_s, tick
                )
                if event is not None:
                    event("done", now - t0, tick=tick)
                break
            if now >= next_announce:
                self.announce()
                next_announce = now + 1.0
            if now < next_tick:
                stop.wait(next_tick - now)
                continue
            if now - next_tick > dt:
                rec.overruns += 1
                self._warn_once(
                    "overrun",
                    f"tick {tick + 1} started {1e3 * (now - next_tick):.0f} ms late: the world "
                    f"skips to now (an overrun; later ones are counted in the result)",
                )
                next_tick = now
            next_tick += dt
            tick += 1
            self._tick = tick
            commands = self._commands(rec, tick, now, running)
            if self.estop:
                commands[:] = 0.0
            self.source.step(state, commands, dt)
            terms = state.end_tick()
            if until_done_s is not None:
                done_since = (done_since or now) if self.at_goals_and_still(commands) else None
            self._publish(tick)
            if record is not None:
                record(tick, now - t0, state, terms)
            self._hand_on_events(event)
            self._answer_status(rec)
            if progress is not None:
                progress(tick, now - t0)
        rec.wall_s = time.monotonic() - t0
        self._hand_on_events(event)
        with self._lock:
            rec.rejected = dict(self.rejected)
            rec.lost = {k: list(v) for k, v in self.lost.items()}
            rec.pose_rejected = {k: dict(v) for k, v in getattr(self.source, "rejected", {}).items() if v}
            rec.rejoined = {k: list(v) for k, v in self.rejoined.items()}
            rec.estops = estop_intervals(self._estop_marks, rec.wall_s, tick)
        return rec

    def _hand_on_events(self, event) -> None:
        """The events since the last call, oldest first, to ``event`` (if any): losses and rejoins
        (noted by the liveliness callback) and the parameter versions ``_commands`` recorded."""
        with self._lock:
            pending, self._events = self._events, []
        if event is None:
            return
        for kind, t_s, fields in pending:
            event(kind, t_s, **fields)

    def _commands(self, rec: RealtimeRecord, tick: int, now: float, running: list[int]) -> np.ndarray:
        """The commands (N, 2) [m/s] the robots take at ``tick``: each robot's latest, or zero,
        counted in ``rec``. waiting: no command for a pose yet (none at all, or only the zeros a
        robot sends while it has no pose, tick -1: it is starting, or starting again after a
        restart, which robots_lost / robots_rejoined record); stale: its latest is older
        than cmd_timeout_s; late: for a pose older than the previous tick. ``running``: each
        robot's parameter version so far (changes are recorded)."""
        commands = np.zeros((len(self.ids), 2))
        with self._lock:
            latest = dict(self._latest)
        for i, rid in enumerate(self.ids):
            cmd, received = latest.get(rid, (None, 0.0))
            if cmd is None or cmd.tick < 0:
                rec.waiting[i] += 1
                continue
            if now - received > self.cmd_timeout_s:
                rec.stale[i] += 1
                continue
            if cmd.tick < tick - 1:  # the command for the previous pose missed its period
                rec.late[i] += 1
            commands[i] = cmd.vel
            if cmd.version != running[i]:
                running[i] = cmd.version
                rec.versions.append((cmd.tick, i, cmd.version))
                with self._lock:
                    self._events.append(
                        ("version", cmd.tick / self.rate_hz, {"tick": cmd.tick, "robot": rid, "version": cmd.version})
                    )
        return commands

    def _publish(self, tick: int) -> None:
        """Every robot's pose, except those the pose source has no fresh, plausible pose for
        (motion capture): their agents' watchdogs then send zero."""
        groups = self.task.group_ids
        pos, vel = self.state.pos[0], self.state.vel[0]
        yaw = [math.remainder(y, 2 * math.pi) for y in self.state.yaw[0].tolist()]  # (-pi, pi]
        fresh = getattr(self.source, "fresh", None)
        if self.sensing == "world":  # one message for everyone, instead of N poses and N (N-1) forwards
            self.bus.put(
                self.keys.world_snapshot,
                wire.encode(
                    wire.Snapshot(
                        tick=tick,
                        pos=pos,
                        vel=vel,
                        yaw=np.array(yaw),
                        fresh=(True,) * len(self.ids) if fresh is None else tuple(bool(f) for f in fresh),
                        env={k: v[0] for k, v in self.state.env.items()},
                    )
                ),
                reliable=False,
            )
            return
        for i, rid in enumerate(self.ids):
            if fresh is not None and not fresh[i]:
                continue
            self.bus.put(
                self.keys.world_pose(rid),
                wire.encode(
                    wire.Pose(
                        id=rid,
                        stamp=float(tick),
                        pos=(float(pos[i, 0]), float(pos[i, 1])),
                        vel=(float(vel[i, 0]), float(vel[i, 1])),
                        group=groups[i],
                        yaw=yaw[i],
                    )
                ),
                reliable=False,
            )
        if self.state.env:
            self.bus.put(
                self.keys.env,
                wire.encode(wire.Env(stamp=float(tick), arrays={k: v[0] for k, v in self.state.env.items()})),
                reliable=False,
            )
