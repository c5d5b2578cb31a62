"""``lcv params set`` / ``lcv params get``: hot-swap parameters on a running swarm.

An update is a params table (the same TOML as ``--params``: P alone, or a whole controller), a
target (all robots, ``--robots``, or ``--group``) and a moment (at once, ``--at-tick K`` or
``--at-time T``). Its version is one above every version the swarm has seen.
"""

from __future__ import annotations

import json
import logging
import queue
import sys
import time
from typing import Any

from lcv import files, wire
from lcv.config import read_toml
from lcv.errors import EpisodeError, UserError
from lcv.keys import Keys, check_name
from lcv.transport import Bus, WarnOnce, add_zenoh_arguments, answers, decode_or_warn, options_from_args
from lcv.transport.bus import robot_states as bus_robot_states

log = logging.getLogger("lcv.params")
_warn_once = WarnOnce(log)  # a bad answer is logged once per key, then dropped


def require_swarm(bus: Bus, keys: Keys, where: str) -> None:
    """A UserError (exit 2) unless the swarm's world is reachable through ``bus``: a tool that
    reaches a router without that swarm says so, rather than that no robot answered."""
    if bus.alive_now(keys.all_alive("world")):
        return
    from lcv.transport.trust import running_swarms

    others = [s for s in running_swarms() if s != keys.swarm]
    raise UserError(
        f"--swarm {keys.swarm}: no such swarm at {where}: its world is not there"
        + (
            f" (swarms running on this machine: {', '.join(others)})"
            if others
            else " (no swarm is registered on this machine; pass --connect for one elsewhere)"
        )
    )


def check_update(table: dict, st: wire.Status, where: str) -> None:
    """Refuse here what robot ``st`` would refuse (a UserError naming the file and the robot):
    the update over the controller it runs, its task's measurements, its limits."""
    from lcv import tasks
    from lcv.agent.params import SafetyLimits
    from lcv.config import controller_from_dict

    if not st.controller:
        return  # an older robot that does not say what it runs: it checks the update itself
    try:
        base = controller_from_dict(st.controller, where=f"robot {st.id}'s controller")
        c = controller_from_dict(table, base=base, where=where)
        tasks.get(st.task).check_controller(c, where)
    except UserError as e:
        raise UserError(f"{e} (for robot {st.id}; nothing was sent)") from None
    try:
        SafetyLimits(
            max_abs_P=float(st.limits.get("max_abs_P", 1000.0)), max_speed_mps=st.limits.get("max_speed_mps")
        ).check(c)
    except UserError as e:
        raise UserError(f"{where}: {e} (for robot {st.id}; nothing was sent)") from None


def robot_states(bus: Bus, keys: Keys, timeout_s: float = 2.0) -> dict[str, wire.Status]:
    """What every live robot runs now, by id."""
    return bus_robot_states(bus, keys, _warn_once, timeout_s)


def ledger_version(bus: Bus, keys: Keys) -> int:
    """The newest version the world's ledger has seen (0 if none, or no world)."""
    return max(
        (
            u.version
            for _, state in answers(bus, keys.params_state, wire.ParamsState, _warn_once)
            for u in state.updates
        ),
        default=0,
    )


def send_update(
    bus: Bus,
    swarm: str,
    table: dict,
    robots: tuple[str, ...] | None = None,
    group: int | None = None,
    at_tick: int | None = None,
    at_time: float | None = None,
    wait: bool = True,
    timeout_s: float = 10.0,
    states: dict | None = None,
    until: str = "applied",
    where: str = "update",
    check: bool = True,
) -> dict:
    """Publish an update and (with ``wait``) collect every targeted robot's answer, until each
    one applied it (``until="applied"``) or at least accepted it (``until="accepted"``).
    ``check``: first refuse here what a targeted robot would refuse (nothing is sent then).

    Returns {"version", "targets", "applied": {id: tick}, "scheduled": {id: tick},
    "rejected": {id: reason}, "silent": [ids], "latency_s": {id: seconds}}.
    """
    keys = Keys(swarm)
    states = robot_states(bus, keys) if states is None else states
    if not states:
        raise EpisodeError(f"no robot of swarm '{swarm}' answered (is it running? right --connect?)")
    version = max([ledger_version(bus, keys), *(s.version for s in states.values())]) + 1
    if robots is not None:
        unknown = [r for r in robots if r not in states]
        if unknown:
            raise UserError(f"--robots: {', '.join(unknown)} not running (live: {', '.join(sorted(states))})")
    targets = [
        rid for rid, st in states.items() if (robots is None or rid in robots) and (group is None or st.group == group)
    ]
    if not targets:
        raise UserError(f"no live robot matches the target (group {group})")
    for rid in targets if check else ():
        check_update(table, states[rid], where)
    acks: queue.Queue = queue.Queue()
    sub = bus.subscribe(keys.all_acks(), lambda k, p: acks.put((k, p, time.monotonic())))
    update = wire.ParamsUpdate(
        version=version, controller=table, robots=robots, group=group, at_tick=at_tick, at_time=at_time
    )
    # No wait for the ack subscription: this session declared it before the update, and the router
    # handles one session's messages in order, so it routes every ack sent in reply to us.
    sent = time.monotonic()
    bus.put(keys.params, wire.encode(update))
    result: dict[str, Any] = {
        "version": version,
        "targets": sorted(targets),
        "applied": {},
        "scheduled": {},
        "rejected": {},
        "silent": [],
        "latency_s": {},
    }
    pending = set(targets)
    deadline = sent + timeout_s
    try:
        while wait and pending and time.monotonic() < deadline:
            try:
                key, payload, at = acks.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                break
            ack = decode_or_warn(payload, key, wire.Ack, _warn_once)
            if ack is None or ack.version != version or ack.id not in pending:
                continue
            if ack.state == "rejected":
                result["rejected"][ack.id] = ack.reason
                pending.discard(ack.id)
            elif ack.state == "scheduled":
                result["scheduled"][ack.id] = ack.tick
                if until == "accepted":
                    pending.discard(ack.id)
            else:
                result["applied"][ack.id] = ack.tick
                result["latency_s"][ack.id] = round(at - sent, 4)
                pending.discard(ack.id)
    finally:
        bus.unsubscribe(sub)
    result["silent"] = sorted(pending) if wait else []
    return result


def cmd_set(args) -> int:
    check_name(args.swarm, "swarm")
    table = read_toml(args.file)
    table.pop("meta", None)
    robots = tuple(r.strip() for r in args.robots.split(",")) if args.robots else None
    options = options_from_args(args, role="operator")
    with Bus(options) as bus:
        require_swarm(bus, Keys(args.swarm), ", ".join(options.connect))
        r = send_update(
            bus,
            args.swarm,
            table,
            robots=robots,
            group=args.group,
            at_tick=args.at_tick,
            at_time=args.at_time,
            wait=args.wait,
            timeout_s=args.timeout,
            where=str(args.file),
            check=not args.no_local_check,
        )
    if args.json:
        print(json.dumps(r))
    else:
        print(f"version {r['version']} sent to {len(r['targets'])} robot(s)")
        for rid, tick in sorted(r["applied"].items()):
            print(
                f"  {rid}: applied"
                + (f" at tick {tick}" if tick is not None else "")
                + f" ({1000 * r['latency_s'][rid]:.0f} ms)"
            )
        for rid, reason in sorted(r["rejected"].items()):
            print(f"  {rid}: REJECTED: {reason}")
        for rid in r["silent"]:
            print(f"  {rid}: no answer within {args.timeout:g} s")
    return 0 if not args.wait or not (r["rejected"] or r["silent"]) else 1


def cmd_get(args) -> int:
    check_name(args.swarm, "swarm")
    options = options_from_args(args, role="observer")
    with Bus(options) as bus:
        require_swarm(bus, Keys(args.swarm), ", ".join(options.connect))
        states = robot_states(bus, Keys(args.swarm))
    if args.json:
        print(json.dumps({rid: files.to_builtin(vars(st)) for rid, st in sorted(states.items())}))
        return 0
    if not states:
        print(f"no robot of swarm '{args.swarm}' answered", file=sys.stderr)
        return 1
    for rid, st in sorted(states.items()):
        print(
            f"{rid:10s} v{st.version:<4d} {st.digest}  group {st.group}  {st.task}"
            + ("  E-STOP" if st.estopped else "")
        )
    return 0


def register(sub) -> None:
    p = sub.add_parser("params", help="hot-swap parameters on a running swarm (set / get)")
    psub = p.add_subparsers(dest="params_command", required=True, metavar="ACTION")
    s = psub.add_parser("set", help="send a parameter update")
    s.add_argument("file", help="params TOML (P alone, or a whole controller)")
    s.add_argument("--swarm", required=True)
    t = s.add_mutually_exclusive_group()
    t.add_argument("--robots", metavar="IDS", help="comma-separated robot ids (default: all)")
    t.add_argument("--group", type=int, help="only robots of this group")
    w = s.add_mutually_exclusive_group()
    w.add_argument("--at-tick", type=int, metavar="K", help="apply at world tick K (all robots together)")
    w.add_argument("--at-time", type=float, metavar="T", help="apply at wall time T (seconds since the epoch)")
    s.add_argument(
        "--wait",
        action="store_true",
        help="exit 0 once every targeted robot applied it; non-zero with rejections or silence",
    )
    s.add_argument("--timeout", type=float, default=10.0, metavar="S", help="with --wait (default 10 s)")
    s.add_argument(
        "--no-local-check",
        action="store_true",
        help="send even what this tool would refuse (each robot checks it again anyway)",
    )
    s.add_argument("--json", action="store_true")
    add_zenoh_arguments(s, mode="client")
    s.set_defaults(func=cmd_set)
    g = psub.add_parser("get", help="the version and digest each live robot runs now")
    g.add_argument("--swarm", required=True)
    g.add_argument("--json", action="store_true")
    add_zenoh_arguments(g, mode="client")
    g.set_defaults(func=cmd_get)
