"""A bare zenoh-python lockstep client: answer every tick with a 64-byte reply (no law)."""

import signal
import sys
import threading

import zenoh

from transport import ZenohOptions

endpoint, rid = sys.argv[1], sys.argv[2]
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *a: stop.set())
with zenoh.open(ZenohOptions(mode="client", connect=(endpoint,)).config()) as s:
    pub = s.declare_publisher(f"bare/reply/{rid}", congestion_control=zenoh.CongestionControl.BLOCK)
    ticks: list = []
    cond = threading.Condition()

    def on_tick(sample):
        with cond:
            ticks.append(sample.payload.to_bytes())
            cond.notify()

    sub = s.declare_subscriber("bare/tick", on_tick)
    tok = s.liveliness().declare_token(f"bare/alive/{rid}")
    while not stop.is_set():
        with cond:
            cond.wait(0.2)
            todo, ticks[:] = list(ticks), []
        for t in todo:
            pub.put(t[:8] + bytes(56))
    tok.undeclare()
    sub.undeclare()
    pub.undeclare()
