"""An in-process bus with the real Bus's interface (httpx's MockTransport idea), for unit tests
of the roles' logic: no sockets, no zenoh session, delivery in the caller's thread.

Buses attached to one ``MemoryNetwork`` see each other's puts, liveliness tokens and queryables.
Key expressions match with zenoh's own rules (``zenoh.KeyExpr.intersects``). What it does not
model: loss, latency, reordering across buses, congestion; the real-process tests cover those.
"""

from __future__ import annotations

import collections
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh

from .faults import Faults, guard


def _matches(keyexpr: str, key: str) -> bool:
    return zenoh.KeyExpr(keyexpr).intersects(zenoh.KeyExpr(key))


@dataclass(eq=False)
class _Handle:
    bus: MemoryBus
    kind: str  # "sub", "pull", "token", "alive", "queryable"
    keyexpr: str
    callback: Callable | None = None
    ring: collections.deque | None = None
    target: queue.SimpleQueue | queue.Queue | None = None

    def undeclare(self) -> None:
        self.bus.unsubscribe(self)

    def try_recv(self):
        """A pull subscriber's oldest waiting (key, payload), or None."""
        assert self.ring is not None
        return self.ring.popleft() if self.ring else None


@dataclass
class _Payload:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data


@dataclass(eq=False)
class MemoryQuery:
    """A query handed to a queryable's queue: reply, then drop (as a zenoh.Query)."""

    selector: str
    payload: _Payload | None
    replies: list = field(default_factory=list)
    done: threading.Event = field(default_factory=threading.Event)

    def reply(self, key: str, payload: bytes) -> None:
        self.replies.append((key, payload, None))

    def drop(self) -> None:
        self.done.set()


class MemoryNetwork:
    """The buses of one test, as if connected to one router."""

    def __init__(self) -> None:
        self.buses: list[MemoryBus] = []
        self.lock = threading.RLock()
        self.puts: list[tuple[str, bytes]] = []  # every put, in order (for assertions)

    def handles(self, kind: str) -> list[_Handle]:
        with self.lock:
            return [h for b in self.buses for h in b.handles if h.kind == kind]


class MemoryBus:
    """The Bus interface over a MemoryNetwork."""

    def __init__(self, network: MemoryNetwork):
        self.network = network
        self.faults = Faults()
        self.handles: list[_Handle] = []
        with network.lock:
            network.buses.append(self)

    def _add(self, h: _Handle) -> _Handle:
        with self.network.lock:
            self.handles.append(h)
        return h

    # publishing --------------------------------------------------------------------------------
    def put(self, key: str, payload: bytes, reliable: bool = True) -> None:
        with self.network.lock:
            self.network.puts.append((key, payload))
            subs = [h for h in self.network.handles("sub") + self.network.handles("pull") if _matches(h.keyexpr, key)]
        for h in subs:
            if h.kind == "pull" and h.ring is not None:
                h.ring.append(_Sample(key, payload))
            elif h.callback is not None:
                h.callback(key, payload)

    def forget_publisher(self, key: str) -> None:
        """Nothing to forget: puts are not cached here."""

    # receiving ---------------------------------------------------------------------------------
    def subscribe(self, keyexpr: str, callback: Callable[[str, bytes], None]):
        return self._add(_Handle(self, "sub", keyexpr, callback=guard(callback, self.faults)))

    def subscribe_pull(self, keyexpr: str, capacity: int = 256):
        return self._add(_Handle(self, "pull", keyexpr, ring=collections.deque(maxlen=capacity)))

    def drain(self, sub, limit: int = 10_000) -> list[tuple[str, bytes]]:
        out = []
        for _ in range(limit):
            s = sub.try_recv()
            if s is None:
                break
            if self.faults.fits(s.key, s.payload):
                out.append((s.key, s.payload))
        return out

    def subscribe_queue(self, keyexpr: str, q: queue.SimpleQueue | queue.Queue):
        return self.subscribe(keyexpr, lambda k, p: q.put((k, p)))

    def unsubscribe(self, handle) -> None:
        with self.network.lock:
            if handle not in self.handles:
                return
            self.handles.remove(handle)
            watchers = self.network.handles("alive") if handle.kind == "token" else []
        for w in watchers:
            if _matches(w.keyexpr, handle.keyexpr) and w.callback is not None:
                w.callback(handle.keyexpr, False)

    def token(self, keyexpr: str):
        h = self._add(_Handle(self, "token", keyexpr))
        for w in self.network.handles("alive"):
            if _matches(w.keyexpr, keyexpr) and w.callback is not None:
                w.callback(keyexpr, True)
        return h

    def watch_alive(self, keyexpr: str, callback: Callable[[str, bool], None]):
        h = self._add(_Handle(self, "alive", keyexpr, callback=callback))
        for t in self.network.handles("token"):
            if _matches(keyexpr, t.keyexpr):
                callback(t.keyexpr, True)
        return h

    def alive_now(self, keyexpr: str, timeout_s: float = 1.0) -> list[str]:
        return [t.keyexpr for t in self.network.handles("token") if _matches(keyexpr, t.keyexpr)]

    def serve(self, keyexpr: str, q: queue.SimpleQueue | queue.Queue):
        return self._add(_Handle(self, "queryable", keyexpr, target=q))

    def query(
        self, selector: str, payload: bytes | None = None, timeout_s: float = 10.0
    ) -> list[tuple[str, bytes | None, str | None]]:
        """Hand a query to every matching queryable; the replies of those that answer (reply,
        then drop) within timeout_s."""
        deadline = time.monotonic() + timeout_s
        asked = []
        for h in self.network.handles("queryable"):
            if _matches(h.keyexpr, selector) and h.target is not None:
                mq = MemoryQuery(selector, None if payload is None else _Payload(payload))
                h.target.put(mq)
                asked.append(mq)
        out = []
        for mq in asked:
            if mq.done.wait(max(0.0, deadline - time.monotonic())):
                out += mq.replies
        return out

    def close(self) -> None:
        for h in list(self.handles):
            self.unsubscribe(h)
        with self.network.lock:
            if self in self.network.buses:
                self.network.buses.remove(self)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@dataclass
class _Sample:
    key: str
    payload: bytes
