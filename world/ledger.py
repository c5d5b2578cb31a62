"""The parameters in force for a swarm, kept by the world and served to late joiners.

The world hears every update (``params`` and ``robot/<id>/params``) and answers queries on
``params/state`` with them, oldest first; a robot that starts or restarts mid-run asks before
it moves, and applies those addressed to it exactly as if it had heard them live.
"""

from __future__ import annotations

import logging
import queue
import threading

from lcv import wire
from lcv.keys import Keys
from transport import Bus, WarnOnce, decode_or_warn

log = logging.getLogger("lcv.world")


class ParamsLedger:
    def __init__(self, bus: Bus, swarm: str):
        self.bus, self.keys = bus, Keys(swarm)
        self.updates: list[wire.ParamsUpdate] = []
        self._lock = threading.Lock()
        self._warn_once = WarnOnce(log)
        self.queries: queue.Queue = queue.Queue()
        bus.subscribe(self.keys.params, self._on_update)
        bus.subscribe(f"{self.keys.prefix}/robot/*/params", self._on_update)
        bus.serve(self.keys.params_state, self.queries)
        self._thread = threading.Thread(target=self._serve, name="params-ledger", daemon=True)
        self._thread.start()

    def _on_update(self, key: str, payload: bytes) -> None:
        u = decode_or_warn(payload, key, wire.ParamsUpdate, self._warn_once)
        if u is None:
            return
        with self._lock:
            self.updates = [x for x in self.updates if x.version != u.version or x.robots != u.robots]
            self.updates.append(u)
            self.updates.sort(key=lambda x: x.version)

    def _serve(self) -> None:
        """Answer params/state queries on a thread of our own (not a zenoh callback)."""
        while True:
            q = self.queries.get()
            if q is None:
                return
            with self._lock:
                state = wire.ParamsState(updates=tuple(self.updates))
            try:
                q.reply(self.keys.params_state, wire.encode(state))
            finally:
                q.drop()

    def close(self) -> None:
        self.queries.put(None)
        self._thread.join(timeout=2.0)

    def latest_version(self) -> int:
        with self._lock:
            return self.updates[-1].version if self.updates else 0
