"""A bare zenoh-python lockstep client: answer every tick with a 64-byte reply (no law).
``--cpu K``: on CPU K only, as LocalSwarm runs a lockstep agent. ``--identity DIR``: over mutual
TLS with that identity, as a robot joins a secure swarm (the keys are lcv's, so the router's
access-control rules for robots apply as they do to an agent).

With ``--wire``, the same loop with lcv's codec and nothing else: each tick is decoded as a
``Tick`` (checked, as a robot does) and answered with an encoded ``Command`` (no law, no agent)."""

import os
import signal
import sys
import threading

import zenoh

from lcv.keys import Keys
from lcv.transport import ZenohOptions

endpoint, rid = sys.argv[1], sys.argv[2]
use_wire = "--wire" in sys.argv[3:]
if "--cpu" in sys.argv[3:]:  # as a lockstep agent of a LocalSwarm: one core, zenoh's threads with it
    os.sched_setaffinity(0, {int(sys.argv[sys.argv.index("--cpu") + 1])})
identity = None
if "--identity" in sys.argv[3:]:
    from lcv.transport.pki import Identity

    identity = Identity.load(sys.argv[sys.argv.index("--identity") + 1])
if use_wire:
    from lcv import wire
keys = Keys("bare")  # lcv's keys, as bench_distributed's router uses them
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *a: stop.set())


def reply(payload: bytes) -> bytes:
    if not use_wire:
        return payload[:8] + bytes(56)
    tick = wire.decode(payload, keys.tick, wire.Tick)
    return wire.encode(
        wire.Command(id=rid, episode=tick.episode, tick=tick.tick, vel=(0.0, 0.0), version=0, stamp=0.0, realtime=False)
    )


with zenoh.open(ZenohOptions(mode="client", connect=(endpoint,), identity=identity).config()) as s:
    pub = s.declare_publisher(keys.cmd_vel(rid), congestion_control=zenoh.CongestionControl.BLOCK)
    ticks: list = []
    cond = threading.Condition()

    def on_tick(sample):
        with cond:
            ticks.append(sample.payload.to_bytes())
            cond.notify()

    sub = s.declare_subscriber(keys.tick, on_tick)
    tok = s.liveliness().declare_token(keys.alive("robot", rid, "0"))
    while not stop.is_set():
        with cond:
            cond.wait(0.2)
            todo, ticks[:] = list(ticks), []
        for t in todo:
            pub.put(reply(t))
    tok.undeclare()
    sub.undeclare()
    pub.undeclare()
