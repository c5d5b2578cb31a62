"""``lcv status --swarm S``: one table of a running swarm, refreshed with ``--watch``.

Per robot: liveliness, parameter version and digest, e-stop, safety interventions (from the
robots' own state), and from the real-time world: age of its last command, speed, late and
stale commands, commands refused, losses; then the world's tick, rate, overruns and e-stop.
"""

from __future__ import annotations

import json
import time

from lcv import wire
from lcv.keys import Keys, check_name
from lcv.transport import Bus, add_zenoh_arguments, answers, options_from_args

from .estop import ledger_estop
from .params import _warn_once, require_swarm, robot_states


def world_status(bus: Bus, keys: Keys) -> wire.WorldStatus | None:
    found = answers(bus, keys.world_state, wire.WorldStatus, _warn_once, timeout_s=1.0)
    return found[0][1] if found else None


def snapshot(bus: Bus, keys: Keys) -> dict:
    """Everything the table shows, as plain data."""
    world = world_status(bus, keys)
    robots = robot_states(bus, keys)
    ledger = ledger_estop(bus, keys)
    ids = sorted(set(robots) | set(world.robots if world else ()))
    rows = {}
    for rid in ids:
        st, w = robots.get(rid), (world.robots.get(rid, {}) if world else {})
        rows[rid] = {
            "alive": bool(w.get("alive", st is not None)),
            "version": None if st is None else st.version,
            "digest": None if st is None else st.digest,
            "estopped": None if st is None else st.estopped,
            "interventions": {} if st is None else dict(st.interventions),
            **{k: w.get(k) for k in ("command_age_s", "speed_mps", "late", "stale", "rejected", "lost")},
        }
    return {
        "swarm": keys.swarm,
        "robots": rows,
        "world": None
        if world is None
        else {k: getattr(world, k) for k in ("task", "tick", "rate_hz", "elapsed_s", "overruns", "estop")},
        "estop_ledger": None if ledger is None else ledger.engaged,
    }


def table(s: dict) -> str:
    w = s["world"]
    head = (
        f"swarm {s['swarm']}: "
        + (
            f"{w['task']} tick {w['tick']} at {w['rate_hz']:g} Hz, {w['elapsed_s']:.1f} s, {w['overruns']} overruns"
            if w
            else "world: no live status (lockstep?)"
        )
        + ("  E-STOP ENGAGED" if s["estop_ledger"] else "")
    )
    lines = [
        head,
        f"  {'robot':8s} {'alive':5s} {'ver':>4s} {'digest':12s} {'estop':5s} {'cmd age':>8s} "
        f"{'speed':>7s} {'late':>5s} {'stale':>5s} {'refused':>7s} {'lost':>4s}  interventions",
    ]

    def num(r: dict, k: str, fmt: str) -> str:
        return "-" if r.get(k) is None or r.get(k) == -1.0 else format(r[k], fmt)

    for rid, r in s["robots"].items():
        lines.append(
            f"  {rid:8s} {'yes' if r['alive'] else 'NO':5s} {num(r, 'version', 'd'):>4s} "
            f"{r['digest'] or '-':12s} "
            f"{'STOP' if r['estopped'] else '-':5s} {num(r, 'command_age_s', '.2f'):>8s} "
            f"{num(r, 'speed_mps', '.3f'):>7s} {num(r, 'late', 'd'):>5s} {num(r, 'stale', 'd'):>5s} "
            f"{num(r, 'rejected', 'd'):>7s} {num(r, 'lost', 'd'):>4s}  "
            + (", ".join(f"{k}: {v}" for k, v in r["interventions"].items()) or "-")
        )
    return "\n".join(lines)


def cmd_status(args) -> int:
    check_name(args.swarm, "swarm")
    options = options_from_args(args, role="observer")
    keys = Keys(args.swarm)
    with Bus(options) as bus:
        require_swarm(bus, keys, ", ".join(options.connect))
        rounds = 0
        while True:
            s = snapshot(bus, keys)
            print(json.dumps(s) if args.json else table(s), flush=True)
            rounds += 1
            if not args.watch or (args.count and rounds >= args.count):
                return 0
            time.sleep(args.watch)


def register(sub) -> None:
    p = sub.add_parser("status", help="one table of a running swarm: robots, commands, safety, the world")
    p.add_argument("--swarm", required=True)
    p.add_argument("--watch", type=float, metavar="S", help="refresh every S seconds (until Ctrl-C)")
    p.add_argument("--count", type=int, metavar="N", help="with --watch: stop after N tables")
    p.add_argument("--json", action="store_true")
    add_zenoh_arguments(p, mode="client")
    p.set_defaults(func=cmd_status)
