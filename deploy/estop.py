"""``lcv estop engage | release | status``: the swarm's emergency stop.

The e-stop latches: every robot commands zero from the moment it hears ``engage`` until an
explicit ``release``; the world's ledger remembers it, so a robot that starts or restarts while it
is engaged starts stopped. ``engage`` sends the stop first, to every robot at once, then waits
until every robot alive reports that it is stopped and says how long that took; one alive that
did not confirm is named and the exit code is 1. ``status`` shows the ledger's state and every
robot's, a robot alive but not answering included.

Between two launches of a swarm whose name a launcher holds on this machine (a lab tune), no world
runs to hear it: ``engage`` then latches the e-stop in the swarm's state folder and the next
launch starts with every robot stopped; ``release`` takes the latch back.
"""

from __future__ import annotations

import getpass
import json
import socket
import sys
import time

from lcv import wire
from lcv.errors import EpisodeError
from lcv.keys import Keys, check_name
from lcv.transport import Bus, add_zenoh_arguments, answers, options_from_args

from .params import _warn_once, require_swarm, robot_states


def ledger_estop(bus: Bus, keys: Keys) -> wire.Estop | None:
    """The e-stop in force according to the world's ledger (None: no world answered)."""
    found = answers(bus, keys.estop_state, wire.Estop, _warn_once)
    return found[0][1] if found else None


def alive_robots(bus: Bus, keys: Keys, timeout_s: float = 0.5) -> set[str]:
    """The robots whose liveliness token is up: alive to the router, whether or not they answer."""
    found = (keys.parse_alive(k) for k in bus.alive_now(keys.all_alive("robot"), timeout_s=timeout_s))
    return {p[1] for p in found if p is not None}


def set_estop(bus: Bus, swarm: str, engaged: bool, reason: str, timeout_s: float = 5.0) -> dict:
    """Engage or release: the e-stop goes out first, to every robot at once, whatever else is
    down; then every robot that is alive (its liveliness token) or answers is asked until each
    reports the new state or ``timeout_s`` passes.

    Returns {"robots": [ids], "confirmed": {id: seconds after the send}, "unconfirmed": [ids]}:
    unconfirmed are the robots alive that did not report the new state (hung, or cut off)."""
    keys = Keys(swarm)
    sent = time.monotonic()
    bus.put(keys.estop, wire.encode(wire.Estop(engaged=engaged, reason=reason)))
    robots = alive_robots(bus, keys)
    confirmed: dict[str, float] = {}
    deadline = sent + timeout_s
    while time.monotonic() < deadline:
        states = robot_states(bus, keys, timeout_s=max(0.05, min(0.5, deadline - time.monotonic())))
        robots |= set(states)
        for rid, st in states.items():
            if st.estopped == engaged and rid not in confirmed:
                confirmed[rid] = round(time.monotonic() - sent, 3)
        if robots and robots <= set(confirmed):
            break
    return {"robots": sorted(robots), "confirmed": confirmed, "unconfirmed": sorted(robots - set(confirmed))}


def between_launches(args) -> bool:
    """Whether no swarm of the name runs on this machine now but a launcher holds its name (a lab
    tune between two launches). Only for a swarm found by its name (no --connect, --identity,
    --insecure or --zenoh-config)."""
    from lcv.transport.trust import find_swarm, name_held

    by_name = not (args.connect or args.identity or args.insecure or args.zenoh_config)
    return by_name and find_swarm(args.swarm) is None and name_held(args.swarm)


def latch_status(args) -> int:
    """``lcv estop status`` between two launches: the e-stop kept for the next one."""
    from lcv.transport.trust import latched_estop

    reason = latched_estop(args.swarm)
    if args.json:
        print(json.dumps({"ledger": None, "robots": {}, "latched": None if reason is None else {"reason": reason}}))
    else:
        print(
            f"swarm {args.swarm} is between two launches (no world runs now): "
            + ("the e-stop is not latched" if reason is None else f"the e-stop is LATCHED ({reason})")
        )
    return 0


def cmd_estop(args) -> int:
    check_name(args.swarm, "swarm")
    reason = args.reason or f"lcv estop {args.action} by {getpass.getuser()}@{socket.gethostname()}"
    if between_launches(args):
        from lcv.transport.trust import find_swarm, keep_estop

        if args.action == "status":
            return latch_status(args)

        engaged = args.action == "engage"
        keep_estop(args.swarm, engaged, reason)
        if find_swarm(args.swarm) is None:  # else a launch came up meanwhile: tell it on the wire too
            if args.json:
                print(json.dumps({"robots": [], "confirmed": {}, "unconfirmed": [], "latched": engaged}))
            else:
                print(
                    f"swarm {args.swarm} is between two launches (no world runs now; its robots get no command): "
                    + (
                        "the e-stop is LATCHED: its next launch starts with every robot stopped "
                        f"(lcv estop release --swarm {args.swarm} lets them move)"
                        if engaged
                        else "the latched e-stop is released: its next launch lets the robots move"
                    )
                )
            return 0
    options = options_from_args(args, role="observer" if args.action == "status" else "operator")
    with Bus(options) as bus:
        keys = Keys(args.swarm)
        if args.action == "status":
            require_swarm(bus, keys, ", ".join(options.connect))
            ledger = ledger_estop(bus, keys)
            states = robot_states(bus, keys)
            # a robot alive but silent is named too: its state is unknown, not "running"
            stopped = {
                rid: (states[rid].estopped if rid in states else None)
                for rid in sorted(alive_robots(bus, keys) | set(states))
            }
            if args.json:
                print(
                    json.dumps(
                        {
                            "ledger": None if ledger is None else {"engaged": ledger.engaged, "reason": ledger.reason},
                            "robots": stopped,
                        }
                    )
                )
            else:
                print(
                    "world ledger: "
                    + (
                        "no answer"
                        if ledger is None
                        else ("ENGAGED" if ledger.engaged else "released") + f" ({ledger.reason})"
                    )
                )
                for rid, s in stopped.items():
                    print(f"  {rid:10s} {'alive, not answering' if s is None else 'STOPPED' if s else 'running'}")
            return 0 if None not in stopped.values() else 1
        engaged = args.action == "engage"
        r = set_estop(bus, args.swarm, engaged, reason, timeout_s=args.timeout)  # the stop first, then checks
        if not r["robots"]:
            require_swarm(bus, keys, ", ".join(options.connect))
            raise EpisodeError(f"no robot of swarm '{args.swarm}' is alive or answered")
    if args.json:
        print(json.dumps(r))
    else:
        word = "stopped" if engaged else "released"
        print(f"e-stop {'ENGAGED' if engaged else 'released'}: {len(r['confirmed'])}/{len(r['robots'])} robots {word}")
        for rid, s in sorted(r["confirmed"].items()):
            print(f"  {rid}: {word} within {1000 * s:.0f} ms")
        for rid in r["unconfirmed"]:
            print(f"  {rid}: alive, did NOT confirm within {args.timeout:g} s", file=sys.stderr)
    return 0 if not r["unconfirmed"] else 1


def register(sub) -> None:
    p = sub.add_parser("estop", help="engage, release or show the swarm's latching emergency stop")
    p.add_argument("action", choices=["engage", "release", "status"])
    p.add_argument("--swarm", required=True)
    p.add_argument("--reason", help="recorded with the e-stop (default: the command)")
    p.add_argument(
        "--timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="wait this long for every robot to confirm (default 5 s)",
    )
    p.add_argument("--json", action="store_true")
    add_zenoh_arguments(p, mode="client")
    p.set_defaults(func=cmd_estop)
