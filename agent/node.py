"""The robot process: one robot, its own Zenoh session, the law, hot-swap and safety.

Single-threaded by design: zenoh callbacks only queue messages or write latest-only dicts, and
the main loop does everything else, so a control step is atomic with respect to parameter
updates. Two ways to run, chosen by the world's episode announcement:

- lockstep: answer each ``Tick`` addressed to this robot with the command for that tick;
- real time: on each new own pose (from the world or mocap; or on a fixed-rate timer with
  ``rate_hz``), read the fresh neighbour poses, compute, send. A stale own pose or the e-stop
  gives zero velocity; a watchdog sends zero when poses stop coming.
"""

from __future__ import annotations

import logging
import math
import queue
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Protocol

from lcv import kernel, lean, tasks, wire
from lcv.config import controller_from_dict, controller_to_dict
from lcv.controller import Controller
from lcv.errors import ConfigError, LcvError, WireError
from lcv.keys import Keys, cell_of, cells_within
from lcv.tasks.base import Task
from lcv.transport import (
    Bus,
    Clock,
    StopFlag,
    SystemClock,
    WarnOnce,
    answers,
    decode_or_warn,
    instance_id,
    watch_parent,
)

from .neighbours import NeighbourTable, Roster, sensed_view, snapshot_view, table_view
from .params import ParamsState, SafetyLimits, targets
from .safety import Envelope, SafetyState

log = logging.getLogger("lcv.agent")
POSE_EVENT = ("", b"")  # inbox item meaning "a new own pose arrived"
CELLS_PER_RANGE = 2  # spatial cell side = sensing range / 2
CELL_MARGIN = 0.25  # recompute the subscribed cells after moving this fraction of a cell


class VelocityOutput(Protocol):
    """Where a robot's command goes: the wire (always) and a robot driver (``agent.drivers``).
    send: each command (world frame) with the yaw [rad] of the pose it was computed from (None
    in lockstep); estop: zero now, and hold it; close: zero, then let go (the agent is stopping)."""

    def send(self, cmd: wire.Command, yaw: float | None) -> None: ...

    def estop(self) -> None: ...

    def close(self) -> None: ...


class WireOutput:
    """Publish commands on ``robot/<id>/cmd_vel`` (reliable in lockstep, latest-only in real time)."""

    def __init__(self, bus: Bus, keys: Keys, rid: str):
        self.bus, self.key = bus, keys.cmd_vel(rid)

    def send(self, cmd: wire.Command, yaw: float | None) -> None:
        self.bus.put(self.key, wire.encode(cmd), reliable=not cmd.realtime)

    def estop(self) -> None:
        pass  # the agent sends a zero command itself

    def close(self) -> None:
        pass


@dataclass(frozen=True)
class AgentOptions:
    """stale_s: own pose / neighbour age beyond which they are not used [s] (the watchdog).
    rate_hz: real-time control on a fixed-rate timer (None: on each new own pose).
    limits: what parameter updates this robot accepts; its max_speed_mps is the robot's top
    speed (None: the task's). max_accel_mps2, geofence_m: the safety envelope's acceleration
    limit and fence half-width (None: none; the fence defaults to the task's when it has one).
    parent_pid: exit when that process is gone (local launches)."""

    stale_s: float = 0.5
    rate_hz: float | None = None
    limits: SafetyLimits = SafetyLimits()
    max_accel_mps2: float | None = None
    geofence_m: float | None = None
    parent_pid: int | None = None


class Agent:
    def __init__(
        self,
        bus: Bus,
        swarm: str,
        rid: str,
        task: Task,
        controller: Controller,
        options: AgentOptions = AgentOptions(),
        outputs: list[VelocityOutput] | None = None,
        clock: Clock | None = None,
    ):
        self.bus, self.keys, self.id, self.task = bus, Keys(swarm), rid, task
        self.clock = clock or SystemClock()
        self.options = options
        top = options.limits.max_speed_mps if options.limits.max_speed_mps is not None else task.max_speed_mps
        limits = replace(options.limits, max_speed_mps=top)
        self.params = ParamsState(controller=controller, limits=limits)
        limits.check(controller)  # a launch controller faster than the robot is a launch error
        self.safety = SafetyState(
            Envelope(
                top_speed_mps=top,
                dt_s=task.dt_s,
                max_accel_mps2=options.max_accel_mps2,
                geofence_m=options.geofence_m if options.geofence_m is not None else task.geofence_m,
            ),
            robot=rid,
        )
        self.launch_controller = controller  # from --params (or the task preset)
        self.outputs = outputs if outputs is not None else [WireOutput(bus, self.keys, rid)]
        self.instance = instance_id()
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()  # C-implemented: a tenth of Queue's cost
        self.queries: queue.SimpleQueue = queue.SimpleQueue()  # robot/<id>/state queries, answered in the loop
        self.own_pose: tuple[wire.Pose, float] | None = None  # latest from world/<id>/pose (or the snapshot)
        self.snapshot: tuple[wire.Snapshot, float] | None = None  # latest, with the world sensing
        self.env: wire.Env | None = None
        self.table = NeighbourTable(rid, options.stale_s)
        self.episode: wire.Episode | None = None
        self.roster: Roster | None = None
        self.estopped = False
        self._cells: dict[tuple[int, int], object] = {}
        self._pose_key: str | None = None  # robot/<id>/pose/<cell>: where this robot's pose goes
        self._pose_cell: tuple[int, int] | None = None
        self._cells_at: tuple[float, float] | None = None  # where the cell set was last computed
        self._warn_once = WarnOnce(log)
        self.commands_sent = 0
        self.missed_deadlines = 0  # timer mode: periods that started late
        self._zero_reason = ""
        self.heard: set[str] = set()  # robots whose pose this robot has received
        env = task.environment
        self._env_shapes = {} if env is None else env.shapes()
        self._law: tuple[Controller, lean.Law | kernel.ViewLaw] | None = None  # the running controller, compiled
        self._law_runs_on = ""  # what computes it (logged when it changes)
        self._handlers: dict[type, Callable] = {
            wire.Tick: self._on_tick,
            wire.Episode: self._on_episode,
            wire.ParamsUpdate: self._on_params,
            wire.Estop: self._on_estop,
        }
        self._next_step = self.clock.monotonic()  # timer mode: when the next control step is due
        self._last_stamp: float | None = None  # stamp of the own pose the last step used
        self._tick_key = self.keys.tick  # lockstep ticks to every robot (_answer_tick)
        self._episode_utf8, self._id_utf8 = b"", rid.encode()
        self._cmd_key = self.keys.cmd_vel(rid)
        self._wire_only = len(self.outputs) == 1 and type(self.outputs[0]) is WireOutput

    # --- wiring ---------------------------------------------------------------------------------
    def start(self) -> None:
        k = self.keys
        for key in (k.episode, k.tick, k.robot_tick(self.id), k.params, k.robot_params(self.id), k.estop):
            self.bus.subscribe_queue(key, self.inbox)
        self.bus.serve(k.state(self.id), self.queries)
        self.bus.subscribe(k.world_pose(self.id), self._on_own_pose)
        self.bus.subscribe(k.env, self._on_env)
        self.bus.subscribe(k.world_snapshot, self._on_snapshot)
        self.bus.token(k.alive("robot", self.id, self.instance))
        self._ask_for_current_params()
        log.info("robot %s up (instance %s), task %s", self.id, self.instance, self.task.id)

    # callbacks: decode and hand over, nothing else -------------------------------------------------
    def _id_matches(self, key: str, rid: str) -> bool:
        """The robot id in a message's key is the id in its body (a forged pose is dropped)."""
        if self.keys.speaks_for(key, rid):
            return True
        self._warn_once(f"{key}:id", f"{key}: dropped a message that speaks for robot {rid!r}")
        return False

    def _on_own_pose(self, key: str, payload: bytes) -> None:
        pose = decode_or_warn(payload, key, wire.Pose, self._warn_once)
        if pose is not None and self._id_matches(key, pose.id) and pose.id == self.id:
            self.own_pose = (pose, self.clock.monotonic())
            self.inbox.put(POSE_EVENT)  # wakes the loop: pose-driven control

    def _on_snapshot(self, key: str, payload: bytes) -> None:
        """Real time with the world sensing: this robot's row is its own pose (when fresh), the
        other rows are what it senses. Checked like the messages it replaces."""
        ep, roster = self.episode, self.roster
        if ep is None or roster is None or not ep.realtime or ep.sensing != "world":
            return
        snap = decode_or_warn(payload, key, wire.Snapshot, self._warn_once)
        if snap is None:
            return
        N = len(roster.ids)
        bad = self._snapshot_mismatch(
            snap.env,
            pos=(snap.pos.shape, (N, 2)),
            vel=(snap.vel.shape, (N, 2)),
            yaw=(snap.yaw.shape, (N,)),
            fresh=((len(snap.fresh),), (N,)),
        )
        if bad:
            self._warn_once(key + "snapshot", f"{key}: dropped a snapshot: {bad}")
            return
        assert (
            isinstance(snap.pos, wire.Floats)
            and isinstance(snap.vel, wire.Floats)
            and isinstance(snap.yaw, wire.Floats)
        )  # as decoded from the wire
        now = self.clock.monotonic()
        self.snapshot = (snap, now)
        i = roster.index(self.id)
        if not snap.fresh[i]:
            return  # no pose for this robot: its own pose turns stale, the watchdog sends zero
        p, v = snap.pos.values, snap.vel.values
        try:
            pose = wire.checked(
                wire.Pose,
                key,
                id=self.id,
                stamp=float(snap.tick),
                pos=(p[2 * i], p[2 * i + 1]),
                vel=(v[2 * i], v[2 * i + 1]),
                group=self._group(),
                yaw=snap.yaw.values[i],
            )
        except WireError as e:
            self._warn_once(key + "pose", f"dropped a snapshot: {e}")
            return
        self.own_pose = (pose, now)
        self.inbox.put(POSE_EVENT)

    def _on_env(self, key: str, payload: bytes) -> None:
        env = decode_or_warn(payload, key, wire.Env, self._warn_once)
        if env is None:
            return
        bad = self._env_mismatch(env.arrays)
        if bad:
            self._warn_once(key + "shape", f"{key}: dropped an environment message: {bad}")
            return
        self.env = env

    def _snapshot_mismatch(self, env: dict, **shapes: tuple[tuple, tuple]) -> str | None:
        """Why a snapshot does not fit this episode (shapes: field -> (its shape, the episode's)),
        or its environment arrays this task, or None."""
        for name, (got, want) in shapes.items():
            if got != want:
                return f"{name} has shape {got}, expected {want} for the episode's robots"
        return self._env_mismatch(env)

    def _env_mismatch(self, arrays: dict) -> str | None:
        """Why environment arrays do not fit this task (names and shapes), or None."""
        if not arrays and not self._env_shapes:  # a task without an environment (the usual case)
            return None
        got = {k: v.shape for k, v in arrays.items()}
        if got != self._env_shapes:
            return f"environment arrays {got}, this task's are {self._env_shapes}"
        return None

    # --- main loop --------------------------------------------------------------------------------
    def run(self, stop: StopFlag) -> int:
        """Until stopped (or the launcher is gone). Real-time control runs on each new own pose
        (pose-driven, the default) or on a fixed-rate timer (``rate_hz``); without fresh poses, a
        watchdog sends zero."""
        watch_parent(self.options.parent_pid, stop, f"robot {self.id}", log)
        while not stop.is_set():
            try:
                item = self.inbox.get(timeout=self._wait_s())
            except queue.Empty:
                item = None
            self.step(item)
        self._send_zero("stopping")
        self.close_outputs()
        log.info("stopped after %d commands (%d late timer periods)", self.commands_sent, self.missed_deadlines)
        return 0

    def close_outputs(self) -> None:
        """Each output sends zero and lets go (a driver's failure is logged, the others still close)."""
        for out in self.outputs:
            try:
                out.close()
            except Exception as e:
                log.warning("closing output %s failed: %s", type(out).__name__, e)

    def _timer(self) -> bool:
        return self.episode is not None and self.episode.realtime and self.options.rate_hz is not None

    def _wait_s(self) -> float:
        """How long the loop may wait for the next message [s]: until the timer's next step, or
        until the own pose turns stale (so the watchdog's zero goes out at stale_s, not later)."""
        now = self.clock.monotonic()
        if self._timer():
            return max(0.0, self._next_step - now)
        wait = min(0.2, self.options.stale_s)
        if self.own_pose is not None and self.episode is not None and self.episode.realtime:
            until_stale = self.own_pose[1] + self.options.stale_s - now
            if until_stale > 0:
                wait = min(wait, until_stale + 0.002)
        return wait

    def step(self, item) -> None:
        """One pass of the main loop: handle one inbox item (None: the wait timed out), answer
        state queries, run the real-time control step when due (a new own pose, the timer, or
        the watchdog). Tests drive an agent through this with a manual clock and a memory bus;
        the launcher is watched by a thread of its own (``watch_parent``)."""
        timer = self._timer()
        if item is not None and item is not POSE_EVENT:
            try:
                self._handle(*item)
            except Exception as e:  # a message must never kill the robot: log, count, go on
                self.bus.faults.error(item[0], e)
        self._answer_queries()
        now = self.clock.monotonic()
        if self.episode is not None and self.episode.realtime:
            stamp = self.own_pose[0].stamp if self.own_pose else None
            if timer and self.options.rate_hz and now >= self._next_step:
                period = 1.0 / self.options.rate_hz
                if now - self._next_step > period:
                    self.missed_deadlines += 1
                    self._next_step = now
                self._next_step += period
                self._guarded_step()
            elif not timer and (stamp != self._last_stamp or item is None):
                self._last_stamp = stamp
                self._guarded_step()  # new pose, or the watchdog (no pose for a while)

    def status(self) -> wire.Status:
        return wire.Status(
            id=self.id,
            instance=self.instance,
            task=self.task.id,
            group=self._group(),
            version=self.params.version,
            digest=self.params.controller.digest(),
            episode=self.episode.episode if self.episode else None,
            estopped=self.estopped,
            interventions=dict(self.safety.interventions),
            controller=controller_to_dict(self.params.controller),
            limits={"max_abs_P": self.params.limits.max_abs_P, "max_speed_mps": self.params.limits.max_speed_mps},
        )

    def _answer_queries(self) -> None:
        while not self.queries.empty():  # only this thread takes from it
            q = self.queries.get_nowait()
            try:
                q.reply(self.keys.state(self.id), wire.encode(self.status()))
            finally:
                q.drop()

    def _handle(self, key: str, payload: bytes) -> None:
        if key == self._tick_key and self._answer_tick(payload):
            return
        msg = decode_or_warn(payload, key, None, self._warn_once)
        if msg is None:
            return
        handler = self._handlers.get(type(msg))
        if handler is None:
            self._warn_once(key + type(msg).__name__, f"{key}: ignored an unexpected {msg.TYPE} message")
            return
        handler(msg)

    # --- episodes ---------------------------------------------------------------------------------
    def _on_episode(self, ep: wire.Episode) -> None:
        if self.id not in ep.ids:
            return
        error = None
        try:
            if len(ep.ids) != self.task.n_robots or len(set(ep.ids)) != len(ep.ids):
                raise ConfigError(
                    f"episode names {len(ep.ids)} robots ({len(set(ep.ids))} distinct); "
                    f"this robot's scenario has {self.task.n_robots}"
                )
            if tasks.definition(ep.task).id != self.task.id:
                raise ConfigError(f"episode is for task {ep.task}, this robot runs {self.task.id}")
            mine = self.task.scenario.to_json()
            if ep.scenario != mine:
                diff = sorted(k for k in set(mine) | set(ep.scenario) if ep.scenario.get(k) != mine.get(k))
                raise ConfigError(f"episode's scenario differs from this robot's in {', '.join(diff)}")
            if not ep.realtime:  # a lockstep episode starts from a known state: its own, or launch's
                c = (
                    self.launch_controller
                    if ep.controller is None
                    else controller_from_dict(ep.controller, base=self.task.preset, where=f"episode {ep.episode}")
                )
                self.task.check_controller(c, f"episode {ep.episode}")
                self.params.limits.check(c)
                self.params.set(c, ep.version)
            self.episode, self.roster = ep, Roster(ids=ep.ids, task=self.task)
            self._episode_utf8 = ep.episode.encode()
        except LcvError as e:
            error = str(e)
            log.warning("rejected episode %s: %s", ep.episode, e)
        if error is None and ep.realtime and ep.sensing == "robots":
            self._follow_cells()  # before answering: the world starts when every robot has answered
        elif error is None:
            self._leave_cells()  # lockstep or the world sensing: no neighbour poses needed
        self.bus.put(
            self.keys.ready(self.id),
            wire.encode(
                wire.Ready(
                    id=self.id, episode=ep.episode, version=self.params.version, instance=self.instance, error=error
                )
            ),
        )

    def _answer_tick(self, payload: bytes) -> bool:
        """A lockstep tick to every robot answered in one call into the C kernel (lcv.kernel's
        answer_tick: read, checked and computed as decoding it and ``_on_tick`` would), where
        nothing else needs Python: the kernel runs the law, the task has no environment, no
        parameter update is pending and the e-stop is off. The command goes through the safety
        envelope; the C's encoding of it is sent when the envelope left it as it was and the
        wire is the only output, else ``_send`` encodes it. False: decode the payload as any
        message."""
        ep, roster = self.episode, self.roster
        if ep is None or ep.realtime or roster is None or self.estopped or self.params.pending or self._env_shapes:
            return False
        law = self._running_law()
        if not isinstance(law, kernel.ViewLaw):
            return False
        answer = law.answer_tick(
            payload,
            self.clock.time(),
            self._episode_utf8,
            self._id_utf8,
            len(roster.ids),
            roster.index(self.id),
            self.params.version,
        )
        if answer is None:
            return False
        tick, v, pos, encoded = answer
        safe = self.safety.apply(v, pos)
        if safe[0] is v[0] and safe[1] is v[1] and self._wire_only:  # untouched (the same float objects)
            self.bus.put(self._cmd_key, encoded)
            self.commands_sent += 1
        else:
            self._send(safe, tick=tick)
        return True

    def _on_tick(self, t: wire.Tick) -> None:
        roster = self.roster
        if self.episode is None or roster is None or t.episode != self.episode.episode:
            self._warn_once("tick-episode", f"ignored a tick of unknown episode {t.episode}")
            return
        if t.robots is not None and self.id not in t.robots:
            return
        self._apply_due(t.tick)
        i = roster.index(self.id)
        N = len(roster.ids)
        bad = self._snapshot_mismatch(t.env, pos=(t.pos.shape, (N, 2)), vel=(t.vel.shape, (N, 2)))
        if bad:
            self._warn_once("tick-snapshot", f"tick {t.tick}: dropped: {bad}")
            return
        pos, vel = t.pos, t.vel
        assert isinstance(pos, wire.Floats) and isinstance(vel, wire.Floats)  # as decoded from the wire
        view = snapshot_view(self.task, i, pos, vel, t.env or None)
        v = self._command(view)
        self._send(v, tick=t.tick)

    # --- real time --------------------------------------------------------------------------------
    def _guarded_step(self) -> None:
        """A real-time step; if it fails, the robot is stopped and the failure reported."""
        try:
            self._realtime_step()
        except Exception as e:
            self.bus.faults.error(f"{self.keys.prefix}/robot/{self.id} (control step)", e)
            self.safety.count("control step failed: zero")
            self._send_zero("the control step failed")

    def _realtime_step(self) -> None:
        now = self.clock.monotonic()
        own, roster = self.own_pose, self.roster
        if roster is None:
            return
        if own is None or now - own[1] > self.options.stale_s:
            self._send_zero("own pose is stale" if own else "no pose yet")
            return
        pose = own[0]
        self._apply_due(int(pose.stamp))
        world_sensing = self.episode is not None and self.episode.sensing == "world"
        if not world_sensing:
            self._follow_cells()
            if self._pose_key is not None:
                self.bus.put(self._pose_key, wire.encode(pose), reliable=False)
        if self.estopped:
            self._send_zero("e-stop")
            return
        i = roster.index(self.id)
        if world_sensing and self.snapshot is not None:
            view = sensed_view(self.task, i, pose, self.snapshot[0])
        else:
            env = None if self.env is None else self.env.arrays
            self._pull_neighbours(now)
            neighbours = self.table.fresh(now)
            for rid in neighbours.keys() - self.heard:
                self.heard.add(rid)
                log.info("heard neighbour %s", rid)
            view = table_view(self.task, roster, i, pose, neighbours, env)
        self._send(self._command(view), tick=int(pose.stamp))
        self._zero_reason = ""  # moving again: log the next reason to stop

    def _follow_cells(self) -> None:
        """Subscribe to the spatial cells a neighbour in sensing range can be in, and publish our
        own pose on our cell's key. Cells of side R / CELLS_PER_RANGE: finer cells deliver fewer
        poses from beyond the range (about 1.6x the disc's area at 2 per range, 2.9x at 1) for
        more, cheaper subscriptions. The cell set is recomputed only after moving CELL_MARGIN of
        a cell: it covers the range disc grown by that margin, so it always covers the disc."""
        at = self._position()
        if at is None:
            return
        x, y = at
        R = self.task.sensing.range_m
        cell_m = R / CELLS_PER_RANGE
        cell = cell_of(x, y, cell_m)
        if cell != self._pose_cell:  # a new cell: publish there (the key is built only then)
            if self._pose_key is not None:
                self.bus.forget_publisher(self._pose_key)
            self._pose_cell, self._pose_key = cell, self.keys.robot_pose(self.id, cell)
        margin = CELL_MARGIN * cell_m
        if self._cells_at is not None and math.dist(self._cells_at, (x, y)) < margin:
            return
        self._cells_at = (x, y)
        wanted = set(cells_within(x, y, R + margin, cell_m))
        for cell in list(self._cells):
            if cell not in wanted:
                self.bus.unsubscribe(self._cells.pop(cell))
        for cell in wanted - set(self._cells):
            self._cells[cell] = self.bus.subscribe_pull(self.keys.cell_poses(cell))

    def _leave_cells(self) -> None:
        """Drop every cell subscription and the pose publisher (the episode needs neither)."""
        for handle in self._cells.values():
            self.bus.unsubscribe(handle)
        if self._pose_key is not None:
            self.bus.forget_publisher(self._pose_key)
        self._cells, self._cells_at, self._pose_cell, self._pose_key = {}, None, None, None

    def _position(self) -> tuple[float, float] | None:
        """Where this robot is [m]: its own pose while fresh; otherwise the episode's hint (its row
        of ``Episode.pos``, if that has one row per robot of the episode); None if neither."""
        if self.own_pose is not None and self.clock.monotonic() - self.own_pose[1] <= self.options.stale_s:
            return self.own_pose[0].pos
        ep, roster = self.episode, self.roster
        if ep is None or roster is None or ep.pos is None:
            return None
        if ep.pos.shape != (len(roster.ids), 2):
            self._warn_once(
                "episode-pos",
                f"episode {ep.episode}: ignored its positions of shape {ep.pos.shape}, expected {(len(roster.ids), 2)}",
            )
            return None
        assert isinstance(ep.pos, wire.Floats)  # as decoded from the wire
        i = roster.index(self.id)
        x, y = ep.pos.values[2 * i], ep.pos.values[2 * i + 1]
        try:
            return wire.CONVERTERS[wire.Pose]["pos"]((x, y))  # the rule a Pose's position is held to
        except ValueError as e:
            self._warn_once("episode-pos", f"episode {ep.episode}: ignored its position for {self.id}: {e}")
            return None

    def _pull_neighbours(self, now: float) -> None:
        """Move the neighbour poses waiting in the cell subscriptions into the table, each
        robot's newest only. Per key only the last payload is decoded (a ring holds a key's
        poses oldest first): an agent that fell behind decodes one pose per robot, not its
        backlog, and catches up. A robot that changed cells has a pose under each cell's key;
        the higher stamp wins."""
        latest: dict[str, bytes] = {}
        for sub in self._cells.values():
            latest.update(self.bus.drain(sub))  # a key's later payload replaces its earlier one
        newest: dict[str, wire.Pose] = {}
        for key, payload in latest.items():
            pose = decode_or_warn(payload, key, wire.Pose, self._warn_once)
            if pose is None or not self._id_matches(key, pose.id):
                continue
            seen = newest.get(pose.id)
            if seen is None or pose.stamp >= seen.stamp:
                newest[pose.id] = pose
        self.table.update(newest.values(), now)

    # --- the law and its output -------------------------------------------------------------------
    def _running_law(self) -> lean.Law | kernel.ViewLaw:
        """The law of the controller in force, compiled when the controller changes."""
        c = self.params.controller
        if self._law is None or self._law[0] is not c:
            self._law = (c, self._compile(c))
        return self._law[1]

    def _compile(self, c: Controller) -> lean.Law | kernel.ViewLaw:
        """The law of controller c for this robot: the C kernel's where this machine has a build
        that serves it (lcv.kernel), else lcv.lean; the two give bitwise the same commands. Says
        which, when that changes."""
        law: lean.Law | kernel.ViewLaw | None = kernel.view_law(self.task, c)
        if law is not None:
            which = "the C kernel"
        else:
            law = lean.Law.of(c, self.task.goal_tolerance_m)
            which = "lcv.lean (" + (
                "no build of the C kernel here: python -m lcv.kernel makes one)"
                if kernel.prebuilt() is None
                else "the C kernel does not serve this controller)"
            )
        if which != self._law_runs_on:
            log.info("the law runs on %s", which)
            self._law_runs_on = which
        return law

    def _command(self, view: lean.View) -> tuple[float, float]:
        """The law's command for a view (bitwise the batch engine's), through the safety envelope;
        zero while e-stopped or if the law fails (logged with its error, counted)."""
        if self.estopped:
            self.safety.stop()
            return 0.0, 0.0
        try:
            v = self._running_law().command(view)
        except Exception as e:  # a bug in a measure or a controller must stop this robot, loudly
            self._warn_once("law-error", f"the law failed ({type(e).__name__}: {e}): sending zero")
            self.safety.count("law error: zero")
            self.safety.stop()
            return 0.0, 0.0
        return self.safety.apply(v, view.pos)

    def _send(self, v: tuple[float, float], tick: int) -> None:
        cmd = wire.Command(
            id=self.id,
            episode=self.episode.episode if self.episode else "",
            tick=tick,
            vel=(float(v[0]), float(v[1])),
            version=self.params.version,
            stamp=self.clock.time(),
            realtime=bool(self.episode and self.episode.realtime),
        )
        yaw = self.own_pose[0].yaw if self.own_pose is not None and cmd.realtime else None
        for out in self.outputs:
            out.send(cmd, yaw)
        self.commands_sent += 1

    def _send_zero(self, why: str) -> None:
        self.safety.stop()
        if self.episode is not None and self.episode.realtime:
            if why != self._zero_reason:
                log.info("sending zero velocity: %s", why)
            self._zero_reason = why
            self._send((0.0, 0.0), tick=int(self.own_pose[0].stamp) if self.own_pose else -1)

    # --- parameters and e-stop --------------------------------------------------------------------
    def _on_estop(self, e: wire.Estop) -> None:
        """Latching: engaged until an explicit release (with TLS, only the operator may send one)."""
        if e.engaged != self.estopped:
            log.warning("e-stop %s: %s", "ENGAGED" if e.engaged else "released", e.reason)
        self.estopped = e.engaged
        if e.engaged:
            for out in self.outputs:
                out.estop()
            self._send_zero("e-stop")

    def _on_params(self, u: wire.ParamsUpdate) -> None:
        if not targets(u, self.id, self._group()):
            return
        try:
            c = self.params.validate(u, self.task)
        except LcvError as e:
            log.warning("rejected parameter update v%d: %s", u.version, e)
            self._ack(u.version, "rejected", reason=str(e))
            return
        self.params.accept(u, c)
        if u.at_tick is None and u.at_time is None:
            self._apply_due(None)
        else:
            self._ack(u.version, "scheduled", tick=u.at_tick)

    def _apply_due(self, tick: int | None) -> None:
        """Apply pending updates whose moment has come; called only between control steps."""
        if not self.params.pending:
            return
        for version in self.params.due(tick, self.clock.time()):
            log.info("now running parameters v%d (%s)", version, self.params.controller.digest())
            self._ack(version, "applied", tick=tick)

    def _ack(self, version: int, state: str, reason: str | None = None, tick: int | None = None) -> None:
        self.bus.put(
            self.keys.ack(self.id),
            wire.encode(
                wire.Ack(
                    id=self.id,
                    version=version,
                    state=state,
                    reason=reason,
                    running=self.params.version,
                    digest=self.params.controller.digest(),
                    tick=tick,
                )
            ),
        )

    def _group(self) -> int:
        """This robot's group in the current episode (-1 before the first episode)."""
        if self.roster is None:
            return -1
        return self.task.group_ids[self.roster.index(self.id)]

    def _ask_for_current_params(self) -> None:
        """A late joiner or a restarted robot asks for the e-stop and the parameters in force
        before it moves (a robot that starts while the e-stop is engaged starts stopped)."""
        for _, e in self._ask(self.keys.estop_state, wire.Estop):
            if e.engaged:
                self._on_estop(e)
        for _, state in self._ask(self.keys.params_state, wire.ParamsState):
            for u in state.updates:
                self._on_params(u)

    def _ask(self, selector: str, expect) -> list:
        """The decoded replies to a state query (none if the network is closed or nobody answers)."""
        try:
            return answers(self.bus, selector, expect, self._warn_once, timeout_s=1.0)
        except Exception as e:  # zenoh errors on a closed or unreachable network
            log.info("no answer on %s (%s)", selector, e)
            return []
