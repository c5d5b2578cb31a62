"""``lcv estop engage | release | status``: the swarm's emergency stop.

The e-stop latches: every robot commands zero from the moment it hears ``engage`` until an
explicit ``release``; the world's ledger remembers it, so a robot that starts or restarts while it
is engaged starts stopped. ``engage`` waits until every live robot reports that it is stopped and
says how long that took; ``status`` shows the ledger's state and every robot's.
"""

from __future__ import annotations

import json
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


def set_estop(bus: Bus, swarm: str, engaged: bool, reason: str, timeout_s: float = 5.0) -> dict:
    """Engage or release; wait until every live robot reports the new state.
    Returns {"robots": [ids], "confirmed": {id: seconds}, "silent": [ids]}."""
    keys = Keys(swarm)
    robots = robot_states(bus, keys)
    sent = time.monotonic()
    bus.put(keys.estop, wire.encode(wire.Estop(engaged=engaged, reason=reason)))
    confirmed: dict[str, float] = {}
    deadline = sent + timeout_s
    while len(confirmed) < len(robots) and time.monotonic() < deadline:
        for rid, st in robot_states(bus, keys, timeout_s=0.5).items():
            if st.estopped == engaged and rid not in confirmed:
                confirmed[rid] = round(time.monotonic() - sent, 3)
    return {"robots": sorted(robots), "confirmed": confirmed, "silent": sorted(set(robots) - set(confirmed))}


def cmd_estop(args) -> int:
    check_name(args.swarm, "swarm")
    options = options_from_args(args, role="observer" if args.action == "status" else "operator")
    with Bus(options) as bus:
        keys = Keys(args.swarm)
        require_swarm(bus, keys, ", ".join(options.connect))
        if args.action == "status":
            ledger = ledger_estop(bus, keys)
            stopped = {rid: st.estopped for rid, st in sorted(robot_states(bus, keys).items())}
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
                    print(f"  {rid:10s} {'STOPPED' if s else 'running'}")
            return 0
        engaged = args.action == "engage"
        reason = args.reason or f"lcv estop {args.action}"
        r = set_estop(bus, args.swarm, engaged, reason, timeout_s=args.timeout)
    if not r["robots"]:
        raise EpisodeError(f"no robot of swarm '{args.swarm}' answered (is it running? right --connect?)")
    if args.json:
        print(json.dumps(r))
    else:
        word = "stopped" if engaged else "released"
        print(f"e-stop {'ENGAGED' if engaged else 'released'}: {len(r['confirmed'])}/{len(r['robots'])} robots {word}")
        for rid, s in sorted(r["confirmed"].items()):
            print(f"  {rid}: {word} within {1000 * s:.0f} ms")
        for rid in r["silent"]:
            print(f"  {rid}: did not confirm within {args.timeout:g} s", file=sys.stderr)
    return 0 if not r["silent"] else 1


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
