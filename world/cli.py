"""``lcv world``: the world process (Zenoh router, simulator clock, recorder)."""

from __future__ import annotations

import argparse
import logging
import os
import queue
from pathlib import Path
from typing import Any

import numpy as np

from lcv import tasks, wire
from lcv.cliargs import exit_code
from lcv.errors import EpisodeError, UserError, WireError
from lcv.files import write_json
from lcv.inventory import MOCAP_SYSTEMS
from lcv.keys import Keys, check_name
from lcv.tasks.base import sum_over_ticks, total_cost
from lcv.transport import (
    Bus,
    StopFlag,
    WarnOnce,
    add_zenoh_arguments,
    instance_id,
    options_from_args,
    setup_logging,
    watch_parent,
)
from lcv.transport.bus import robot_states
from lcv.transport.trust import acl, name_held, register_swarm, unregister_swarm

from .batch import spawns
from .ledger import ParamsLedger
from .lockstep import LockstepWorld
from .realtime import RealtimeWorld
from .recording import Recorder, lcv_version
from .tick import WorldState

log = logging.getLogger("lcv.world")


def robot_ids(n: int) -> tuple[str, ...]:
    """The default robot ids of a local swarm: r0, r1, ..."""
    return tuple(f"r{i}" for i in range(n))


def add_record_error_argument(p: argparse.ArgumentParser) -> None:
    """What a real-time world does when its recording cannot be written (``lcv world``, ``lcv up``)."""
    p.add_argument(
        "--on-record-error",
        choices=("stop", "continue"),
        default="stop",
        help="real time: when the recording cannot be written (a full disk): e-stop every robot and end the run "
        "(stop, the default), or go on without a recording (continue)",
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--swarm", required=True, help="swarm name (keys live under lcv/<swarm>/)")
    p.add_argument("--task", required=True, help="task name or id")
    p.add_argument("--ids", help="comma-separated robot ids, in update order (default r0..r{N-1})")
    tasks.add_scenario_arguments(p)
    p.add_argument(
        "--realtime", action="store_true", help="stream poses at a fixed rate instead of serving lockstep episodes"
    )
    p.add_argument("--rate", type=float, metavar="HZ", help="real-time rate (default 1/dt of the task)")
    p.add_argument(
        "--sensing",
        choices=wire.SENSING,
        default="robots",
        help="real time: robots (each robot is sent its own pose and hears its neighbours', "
        "the default) or world (the world sends every pose in one snapshot per tick: for a "
        "motion-capture lab, where every pose comes from one place anyway, and large "
        "simulated swarms)",
    )
    p.add_argument("--duration", type=float, metavar="S", help="real time: stop after S seconds")
    p.add_argument("--seed", type=int, default=0, help="real time: spawn seed (default 0)")
    p.add_argument("--out", metavar="DIR", help="real time: write recording.npz and result.json here")
    add_record_error_argument(p)
    p.add_argument(
        "--until-done",
        type=float,
        metavar="S",
        help="real time: end the run once every robot has been at its goal and still for S seconds "
        "(a task with goals; a lab run ends so when the swap is done)",
    )
    p.add_argument(
        "--start-within",
        type=float,
        metavar="M",
        help="real time, motion capture: start only once every robot is within M metres of its start "
        "and still (a lab tune's episodes); else fail after --wait",
    )
    p.add_argument(
        "--wait",
        type=float,
        default=30.0,
        metavar="S",
        help="real time: wait this long for every robot before starting (default 30 s)",
    )
    p.add_argument(
        "--cmd-timeout",
        type=float,
        default=0.5,
        metavar="S",
        help="real time: a command older than this is replaced by zero (default 0.5 s)",
    )
    p.add_argument(
        "--tick-timeout",
        type=float,
        default=2.0,
        metavar="S",
        help="lockstep: a robot silent this long fails the episode (default 2 s)",
    )
    m = p.add_argument_group("motion capture (real time: poses measured instead of simulated)")
    m.add_argument(
        "--mocap",
        choices=MOCAP_SYSTEMS,
        metavar="SYSTEM",
        help=f"{', '.join(MOCAP_SYSTEMS)} (the motioncapture package)",
    )
    m.add_argument("--mocap-host", default="127.0.0.1", help="the mocap server (default 127.0.0.1)")
    m.add_argument("--mocap-timeout", type=float, default=5.0, metavar="S", help="connect timeout (default 5 s)")
    m.add_argument("--bodies", metavar="ID=BODY,...", help="each robot's rigid body name (default: its id)")
    m.add_argument("--lab-flip", default="", metavar="AXES", help="flip these lab axes: x, y or xy (the paper's: xy)")
    m.add_argument("--lab-rotation", type=float, default=0.0, metavar="DEG", help="then rotate by this [deg]")
    m.add_argument("--lab-origin", default="0,0", metavar="X,Y", help="then subtract this point [m]")
    m.add_argument(
        "--replay",
        metavar="FILE.mcap",
        help="real time: take the poses of a recording, tick by tick (its rate and length by default)",
    )
    m.add_argument(
        "--inventory",
        metavar="LAB.toml",
        help="take the mocap system, its settings, the frame transform and the rigid bodies from "
        "a lab inventory (instead of the flags above)",
    )
    p.add_argument("--parent-pid", type=int, help=argparse.SUPPRESS)
    p.add_argument("-v", "--verbose", action="store_true")
    add_zenoh_arguments(p, mode="router")


def world_needs(args) -> tuple[str, ...]:
    """A real-time world records (--out) and may replay a recording or read motion capture."""
    needs = ("record",) if args.out or args.replay else ()
    if args.inventory:
        from lcv import inventory

        return (*needs, "ros2" if inventory.load(args.inventory).mocap.ros else "mocap")
    return (*needs, "mocap") if args.mocap else needs


def ids_from_args(args, task) -> tuple[str, ...]:
    if args.ids:
        ids = tuple(x.strip() for x in args.ids.split(",") if x.strip())
        for rid in ids:
            check_name(rid, "robot id")
        if len(set(ids)) != len(ids):
            raise UserError("--ids: robot ids must be distinct")
    else:
        ids = robot_ids(task.n_robots)
    if len(ids) != task.n_robots:
        raise UserError(
            f"--ids names {len(ids)} robots; the scenario has robots = {task.n_robots} (set --robots {len(ids)})"
        )
    return ids


def announce_ready(bus: Bus, swarm: str) -> None:
    """Declare the world's liveliness token: last, once everything it serves is declared."""
    bus.token(Keys(swarm).alive("world", "world", instance_id()))


def serve_lockstep(bus: Bus, args, task, ids, stop: StopFlag) -> int:
    world = LockstepWorld(bus, args.swarm, task, ids, tick_timeout_s=args.tick_timeout)
    requests: queue.Queue = queue.Queue()
    keys = Keys(args.swarm)
    bus.serve(keys.run, requests)
    announce_ready(bus, args.swarm)
    log.info("world serving lockstep episodes of %s for %s", task.id, ", ".join(ids))
    while not stop.is_set():
        try:
            query = requests.get(timeout=0.2)
        except queue.Empty:
            continue
        try:
            try:
                req = wire.decode(query.payload.to_bytes() if query.payload else b"", keys.run, wire.RunRequest)
            except WireError as e:
                reply = wire.RunReply.failed(str(e))
            else:
                try:
                    reply = world.run(req)
                except Exception as e:  # a bug must fail this episode, not the world
                    log.exception("episode crashed")
                    reply = wire.RunReply.failed(f"internal error in the world: {type(e).__name__}: {e}")
            query.reply(keys.run, wire.encode(reply))
        finally:
            query.drop()
    return 0


def run_realtime(
    bus: Bus, args, task, ids, stop: StopFlag, secured: bool = False, estop: wire.Estop | None = None
) -> int:
    """A real-time run (``secured``: the world has an identity, so every participant has one;
    ``estop``: the e-stop it starts with, engaged when one was kept from before this launch)."""
    rate = args.rate or 1.0 / task.dt_s
    # Nothing is kept in memory tick by tick: the run goes to disk as it is made (recording.mcap),
    # and the result is computed from that file, so an hours-long run does not grow the world.
    state = WorldState(task, *spawns(task, [args.seed]))
    source: Any = None
    if args.replay:
        from .recording import RecordingSource, read

        recorded = read(args.replay)
        source = RecordingSource(recorded, ids, where=args.replay)
        source.start(state)
        rate = args.rate or float(recorded.metadata.get("rate_hz") or 1.0 / task.dt_s)
        args.duration = args.duration or (len(recorded.tick) - 1) / rate
    elif args.inventory:
        source = inventory_mocap_source(args.inventory, ids)
    elif args.mocap:
        source = flags_mocap_source(args, ids)
    world = RealtimeWorld(
        bus,
        args.swarm,
        task,
        ids,
        state,
        rate_hz=rate,
        cmd_timeout_s=args.cmd_timeout,
        source=source,
        sensing=args.sensing,
    )
    if estop is not None and estop.engaged:
        log.warning(
            "the e-stop is ENGAGED from before this launch (%s): every robot starts stopped; "
            "lcv estop release --swarm %s lets them move",
            estop.reason,
            args.swarm,
        )
        world.set_estop(True, estop.reason)
        bus.put(Keys(args.swarm).estop, wire.encode(estop))  # for an agent that is up already
    announce_ready(bus, args.swarm)
    world.wait_for_robots(stop, args.wait, start_within_m=args.start_within)
    log.info("world streaming %s at %.1f Hz for %s", task.id, rate, ", ".join(ids))
    recorder = None
    if args.out:
        recorder = Recorder(
            Path(args.out) / "recording.mcap",
            {
                "task": task.id,
                "scenario": task.scenario.to_json(),
                "seed": args.seed,
                "ids": list(ids),
                "rate_hz": rate,
                "engine": "realtime",
                "swarm": args.swarm,
                "lcv": lcv_version(),
                "identities": {"world": "world", **{rid: f"robot-{rid}" for rid in ids}} if secured else "insecure",
                "poses": f"replayed from {args.replay}"
                if args.replay
                else ("motion capture" if source is not None else "simulated"),
            },
            task=task,
            ids=ids,
        )

    failed: list[str] = []  # what went wrong with the recording, once

    def guarded(write):
        """A recorder call that turns a full disk (or file-size limit) into a decision, once: end
        the run with every robot stopped (the default), or go on without a recording."""

        def call(*a, **kw):
            if failed:
                return
            try:
                write(*a, **kw)
            except OSError as e:
                assert recorder is not None
                failed.append(f"the recording {recorder.path} could not be written ({e.strerror or e})")
                if args.on_record_error == "continue":
                    log.error("%s: the run goes on WITHOUT a recording (--on-record-error continue)", failed[0])
                    return
                log.error("%s: every robot is e-stopped and the run ends", failed[0])
                world.set_estop(True, f"world: {failed[0]}")  # zero to everyone from this tick on
                bus.put(Keys(args.swarm).estop, wire.encode(wire.Estop(engaged=True, reason=f"world: {failed[0]}")))
                stop.set()

        return call

    def record(tick, t, s, terms):
        assert recorder is not None
        recorder.tick(
            tick,
            t,
            s.pos[0],
            s.vel[0],
            {k: v[0] for k, v in s.env.items()},
            {k: float(v[0]) for k, v in terms.items()},
            yaw=s.yaw[0],
            estop=world.estop,
            fresh=getattr(source, "fresh", None),
        )

    rec = None
    try:  # events go to disk as they happen (a killed world loses at most the last second of them)
        rec = world.run(
            stop,
            args.duration,
            record=None if recorder is None else guarded(record),
            event=None if recorder is None else guarded(recorder.event),
            until_done_s=args.until_done,
        )
    finally:
        if recorder is not None:
            guarded(recorder.close)()
            if failed:
                recorder.abandon()
        if source is not None:
            source.close()
    rec.interventions = robot_interventions(bus, Keys(args.swarm))
    if args.out:
        try:
            write_realtime(
                Path(args.out), task, ids, args.seed, rate, rec, recording_error=failed[0] if failed else None
            )
        except OSError as e:
            raise EpisodeError(f"{args.out}: the run's result could not be written ({e.strerror or e})") from None
    if failed and args.on_record_error != "continue":
        raise EpisodeError(
            f"{failed[0]}: the run was ended at {rec.wall_s:.1f} s with every robot e-stopped "
            f"(lcv estop release --swarm {args.swarm} when the disk has room); lcv report {args.out} reads what was "
            "recorded"
        )
    return 0


def flags_mocap_source(args, ids):
    """The motion-capture pose source the world's flags describe."""
    from lcv.inventory import MocapSpec

    from .mocap import mocap_source

    bodies = {rid: rid for rid in ids}
    for item in (args.bodies or "").split(","):
        if item.strip():
            rid, sep, body = item.partition("=")
            if not sep or rid.strip() not in bodies:
                raise UserError(f"--bodies {item!r}: expected ID=BODY with ID one of {', '.join(ids)}")
            bodies[rid.strip()] = body.strip()
    if set(args.lab_flip) - set("xy"):
        raise UserError(f"--lab-flip {args.lab_flip!r}: name the axes to flip, x, y or xy")
    try:
        origin = tuple(float(v) for v in args.lab_origin.split(","))
    except ValueError:
        origin = ()
    if len(origin) != 2:
        raise UserError(f"--lab-origin {args.lab_origin!r}: expected X,Y in metres")
    spec = MocapSpec(
        system=args.mocap,
        hostname=args.mocap_host,
        flip=args.lab_flip,
        rotation_deg=args.lab_rotation,
        origin_m=(origin[0], origin[1]),
        timeout_s=args.mocap_timeout,
    )
    return mocap_source(spec, bodies, ids)


def inventory_mocap_source(path: str, ids: tuple[str, ...]):
    """The motion-capture pose source a lab inventory describes (its robots must be ``ids``)."""
    from lcv import inventory

    from .mocap import mocap_source

    inv = inventory.load(path)
    if set(inv.ids) != set(ids):
        raise UserError(f"{path}: the inventory's robots {', '.join(inv.ids)} are not this world's {', '.join(ids)}")
    return mocap_source(inv.mocap, {r.id: r.body for r in inv.robots}, ids)


def robot_interventions(bus: Bus, keys: Keys) -> dict[str, dict[str, int]]:
    """What each live robot's safety envelope did, by reason (from their state replies)."""
    states = robot_states(bus, keys, WarnOnce(log), timeout_s=1.0)
    return {rid: dict(st.interventions) for rid, st in sorted(states.items())}


def write_realtime(out: Path, task, ids, seed, rate, rec, recording_error: str | None = None) -> dict:
    """From the run's recording.mcap: recording.npz (pos, vel, env_<name>, versions) and
    result.json (cost, metrics, health; recording_error: why the recording stopped early)."""
    from lcv.tasks.base import Trajectory

    from .recording import read

    out.mkdir(parents=True, exist_ok=True)
    recorded = read(out / "recording.mcap")
    traj = Trajectory(task=task, pos=recorded.pos, vel=recorded.vel, env=recorded.env, cost_terms=recorded.terms)
    versions = np.array(rec.versions, dtype=np.int64).reshape(-1, 3)
    arrays = {"pos": traj.pos, "vel": traj.vel, "versions": versions, **{f"env_{k}": v for k, v in traj.env.items()}}
    np.savez_compressed(out / "recording.npz", **arrays)  # type: ignore[arg-type]  # numpy's stub
    terms = {k: sum_over_ticks(v) for k, v in traj.cost_terms.items()}
    ticks = traj.steps
    clamped = rec.state.clamped[0]
    result = {
        "task": task.id,
        "scenario": task.scenario.to_json(),
        "engine": "realtime",
        "order": "realtime",
        "seed": seed,
        "steps": ticks,
        "rate_hz": rate,
        "ids": list(ids),
        "cost": total_cost(terms),
        "cost_terms": terms,
        "metrics": task.metrics(traj) if ticks else {},
        "wall_s": round(rec.wall_s, 3),
        "world_overruns": rec.overruns,
        "late_commands": dict(zip(ids, rec.late.tolist())),
        "stale_ticks": dict(zip(ids, rec.stale.tolist())),
        "waiting_ticks": dict(zip(ids, rec.waiting.tolist())),
        "speed_clamped_ticks": dict(zip(ids, clamped.tolist())),
        "rejected_commands": dict(sorted(rec.rejected.items())),
        "safety_interventions": rec.interventions,
        "robots_lost": rec.lost,
        "robots_rejoined": rec.rejoined,
        "pose_rejected": rec.pose_rejected,
        "missed_deadline_fraction": float(rec.late.sum() / max(1, ticks * len(ids))),
        "versions": [list(map(int, v)) for v in versions],
        "estops": rec.estops,
        "estop_held_s": round(sum(e["held_s"] for e in rec.estops), 3),
        **({"recording_error": recording_error} if recording_error else {}),
    }
    write_json(out / "result.json", result)
    return result


def run(args) -> int:
    check_name(args.swarm, "swarm")
    from lcv import inventory

    lab = inventory.load(args.inventory) if args.inventory else None
    task = tasks.task_from_args(args, defaults=lab.scenario if lab else None, defaults_from=lab.source if lab else "")
    ids = ids_from_args(args, task)
    setup_logging("world", args.verbose)
    stop = StopFlag().install()
    watch_parent(args.parent_pid, stop, "world", log)
    zenoh_options = options_from_args(args, acl=acl(args.swarm, ids), require_trust=True)
    if zenoh_options.identity is not None and zenoh_options.identity.name != "world":
        raise UserError(f"--identity {args.identity}: is {zenoh_options.identity.name}, not world")
    with Bus(zenoh_options) as bus:
        registry = advertise(args.swarm, zenoh_options)
        # the e-stop is kept between launches while a launcher holds the name (a lab tune); read
        # after advertising, so that one latched meanwhile is either read here or sent to us
        keep = registry is not None and name_held(args.swarm)
        ledger = ParamsLedger(bus, args.swarm, ids, task.group_ids, keep_estop=keep)
        try:
            if args.realtime:
                return run_realtime(
                    bus, args, task, ids, stop, secured=zenoh_options.identity is not None, estop=ledger.estop
                )
            return serve_lockstep(bus, args, task, ids, stop)
        finally:
            ledger.close()
            if registry is not None:
                unregister_swarm(registry)


def advertise(swarm: str, options) -> Path | None:
    """Tell the tools on this machine where this swarm is (the per-user registry), and where its
    identities are when they are beside the world's (a PKI folder made by lcv pki init)."""
    if not options.listen:
        return None
    endpoint = options.listen[0].replace("0.0.0.0", "127.0.0.1").replace("[::]", "[::1]")
    pki_dir = None
    if options.identity is not None and (options.identity.cert.parent.parent / "operator").is_dir():
        pki_dir = options.identity.cert.parent.parent
    return register_swarm(swarm, endpoint, pki_dir, os.getpid())


def register(sub) -> None:
    p = sub.add_parser("world", help="run the world process (router, simulator, recorder)")
    add_arguments(p)
    p.set_defaults(func=run, needs=world_needs)


def main(argv=None) -> int:
    """``python -m lcv.world``: the same as ``lcv world``."""
    p = argparse.ArgumentParser(prog="python -m lcv.world", description="lcv-swarm world process")
    add_arguments(p)
    return exit_code(run, p.parse_args(argv))
