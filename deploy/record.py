"""``lcv record --swarm S [--out FILE.mcap]``: record everything that passes on a swarm's wire.

A recorder role: one observer session subscribed to the swarm's whole key space (``lcv/<S>/**``;
with security on, as the ``observer`` identity, which may receive everything and send nothing).
Every sample is written as it is on the wire (msgpack), one MCAP channel per key, with its receive
time, in small chunks fsynced every second (a killed recorder's file is recovered up to its last
chunk). The zenoh callback only queues; a writer thread writes. If the writer falls behind by more
than ``MAX_BACKLOG`` samples, new ones are dropped and counted, never silently: the count is
printed, logged and stored in the file's summary metadata. Until Ctrl-C or ``--duration``.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from pathlib import Path

from lcv.errors import UserError
from lcv.keys import Keys, check_name
from lcv.transport import Bus, StopFlag, add_zenoh_arguments, options_from_args, setup_logging

log = logging.getLogger("lcv.record")
MAX_BACKLOG = 100_000


class WireRecorder:
    """Queues every sample of a key expression from a zenoh thread; writes them on its own thread."""

    def __init__(self, bus: Bus, keyexpr: str, path: Path, metadata: dict):
        from lcv.world.recording import Recorder

        self.recorder = Recorder(path, metadata)
        self.samples: queue.Queue = queue.Queue(maxsize=MAX_BACKLOG)
        self.written = self.dropped = self.bytes = 0
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._write, name="recorder", daemon=True)
        self._thread.start()
        bus.subscribe(keyexpr, self._on_sample)

    def _on_sample(self, key: str, payload: bytes) -> None:
        try:
            self.samples.put_nowait((key, payload, time.time_ns()))
        except queue.Full:
            self.dropped += 1

    def _write(self) -> None:
        while not (self._done.is_set() and self.samples.empty()):
            try:
                key, payload, t_ns = self.samples.get(timeout=0.2)
            except queue.Empty:
                self.recorder.flush_if_due()
                continue
            self.recorder.wire(key, payload, t_ns)
            self.written += 1
            self.bytes += len(payload)

    def close(self) -> dict:
        self._done.set()
        self._thread.join(timeout=30)
        summary = {"written": self.written, "dropped": self.dropped, "payload_bytes": self.bytes}
        self.recorder.close(summary)
        return summary


def cmd_record(args) -> int:
    from lcv.world.recording import lcv_version

    check_name(args.swarm, "swarm")
    setup_logging("record", args.verbose)
    options = options_from_args(args, role="observer")
    out = Path(args.out or f"{args.swarm}-{time.strftime('%Y%m%d-%H%M%S')}.mcap")
    if out.exists() and not args.force:
        raise UserError(f"--out {out}: exists (--force to overwrite)")
    stop = StopFlag().install()
    with Bus(options) as bus:
        rec = WireRecorder(
            bus,
            f"{Keys(args.swarm).prefix}/**",
            out,
            {
                "kind": "wire",
                "swarm": args.swarm,
                "lcv": lcv_version(),
                "started": time.time(),
                "identity": options.identity.name if options.identity else "insecure",
            },
        )
        print(f"recording swarm {args.swarm} into {out} (Ctrl-C to stop) ...", flush=True)
        t0 = time.monotonic()
        while not stop.wait(1.0):
            if args.duration and time.monotonic() - t0 >= args.duration:
                break
        summary = rec.close()
    mb = out.stat().st_size / 2**20
    print(
        f"wrote {out}: {summary['written']} messages, {mb:.2f} MB over {time.monotonic() - t0:.1f} s"
        + (f"; DROPPED {summary['dropped']} (the writer fell behind)" if summary["dropped"] else "; none dropped")
    )
    return 1 if summary["dropped"] else 0


def register(sub) -> None:
    p = sub.add_parser("record", help="record a swarm's whole wire into an MCAP file (observer role)")
    p.add_argument("--swarm", required=True, help="the swarm to record")
    p.add_argument("--out", metavar="FILE.mcap", help="where (default <swarm>-<date>.mcap here)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: Ctrl-C)")
    p.add_argument("--force", action="store_true", help="overwrite --out")
    p.add_argument("-v", "--verbose", action="store_true")
    add_zenoh_arguments(p, mode="client")
    p.set_defaults(func=cmd_record, needs=("record",))
