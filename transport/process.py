"""Process plumbing shared by every role: the stop flag (signals), instance ids, logging."""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field


@dataclass
class StopFlag:
    """Set by SIGINT / SIGTERM; main loops poll ``stop.is_set()`` or wait on it."""

    event: threading.Event = field(default_factory=threading.Event)

    def install(self) -> StopFlag:
        def handler(signum, frame):
            self.event.set()

        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGHUP, handler)
        return self

    def is_set(self) -> bool:
        return self.event.is_set()

    def wait(self, timeout: float) -> bool:
        return self.event.wait(timeout)

    def set(self) -> None:
        self.event.set()


def instance_id() -> str:
    """A short id telling one run of a process from a restart of the same robot."""
    return os.urandom(6).hex()  # (not uuid: 0.3 MB of an agent's memory for 12 hex digits)


def setup_logging(name: str, verbose: bool) -> None:
    """One-line log records on stderr, tagged with the process role (``agent[r3]``, ``world``)."""
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        stream=sys.stderr,
        format=f"%(asctime)s {name} %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
    )


def watch_parent(parent_pid: int | None, stop: StopFlag, what: str, log: logging.Logger) -> None:
    """Set ``stop`` within 0.2 s of the process ``parent_pid`` going away (even by SIGKILL: a
    launched process never outlives its launcher). None: nothing to watch."""
    if not parent_pid:
        return

    def watch():
        while not stop.is_set():
            if os.getppid() != parent_pid:
                log.warning("%s: launcher %d is gone: stopping", what, parent_pid)
                stop.set()
                return
            time.sleep(0.2)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
