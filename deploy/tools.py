"""``lcv echo``: decode and print live wire traffic (debugging)."""

from __future__ import annotations

import json
import queue
import sys
import time

from lcv import files, wire
from lcv.errors import WireError
from lcv.keys import Keys
from lcv.transport import Bus, StopFlag, add_zenoh_arguments, options_from_args


def summarize(msg) -> dict:
    """A message as plain data, arrays shortened to their shape."""
    out = {"type": msg.TYPE}
    for k, v in vars(msg).items():
        if hasattr(v, "shape") and getattr(v, "size", 0) > 8:
            out[k] = f"<array {'x'.join(map(str, v.shape))}>"
        else:
            out[k] = files.to_builtin(v)
    return out


def cmd_echo(args) -> int:
    keyexpr = args.keyexpr or (Keys(args.swarm).everything if args.swarm else "lcv/**")
    stop = StopFlag().install()
    q: queue.Queue = queue.Queue(maxsize=10000)
    count = 0
    deadline = None if args.duration is None else time.monotonic() + args.duration
    with Bus(options_from_args(args, role="observer")) as bus:
        bus.subscribe(keyexpr, lambda k, p: q.put_nowait((k, p)) if not q.full() else None)
        print(f"listening on {keyexpr} (Ctrl-C to stop)", file=sys.stderr)
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            try:
                key, payload = q.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                body = summarize(wire.decode(payload, key))
            except WireError as e:
                body = {"error": str(e), "bytes": len(payload)}
            print(json.dumps({"key": key, **body}), flush=True)
            count += 1
            if args.count is not None and count >= args.count:
                break
    return 0


def register(sub) -> None:
    p = sub.add_parser("echo", help="print live wire traffic, decoded")
    p.add_argument("keyexpr", nargs="?", help="key expression (default: lcv/<swarm>/** or lcv/**)")
    p.add_argument("--swarm", help="swarm name")
    p.add_argument("--count", type=int, help="stop after this many messages")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    add_zenoh_arguments(p, mode="client")
    p.set_defaults(func=cmd_echo)
