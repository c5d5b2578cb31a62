"""The Bus: a Zenoh session with the few operations the roles need, and the one place that
turns received payloads into messages (``decode_or_warn``)."""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable

import zenoh

from lcv import wire
from lcv.errors import TransportError, WireError

from .config import ZenohOptions
from .faults import Faults, guard


class Bus:
    """A Zenoh session with the few operations the roles need. Callbacks only hand data over
    (a queue put or a dict write); they never block and never call zenoh. Every declared entity
    is undeclared on close, so a process never hangs at exit."""

    def __init__(self, options: ZenohOptions):
        conf = options.config()
        try:
            self.session = zenoh.open(conf)
        except zenoh.ZError as e:
            where = ", ".join(options.listen or options.connect) or "the configured endpoints"
            raise TransportError(
                f"cannot open a Zenoh {options.mode} session on {where}: {str(e).split(' at /')[0]}"
            ) from None
        self.faults = Faults()
        self._handles: list = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._lock = threading.Lock()

    # publishing --------------------------------------------------------------------------------
    def publisher(self, key: str, reliable: bool = True) -> zenoh.Publisher:
        """A cached publisher: reliable ones block on congestion, streams drop (latest-only)."""
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                cc = zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
                prio = zenoh.Priority.INTERACTIVE_HIGH if reliable else zenoh.Priority.DATA
                pub = self.session.declare_publisher(key, congestion_control=cc, priority=prio, express=False)
                self._publishers[key] = pub
            return pub

    def put(self, key: str, payload: bytes, reliable: bool = True) -> None:
        pub = self._publishers.get(key)  # (a dict read is atomic: the lock guards declaring only)
        (pub if pub is not None else self.publisher(key, reliable)).put(payload)

    def forget_publisher(self, key: str) -> None:
        with self._lock:
            pub = self._publishers.pop(key, None)
        if pub is not None:
            pub.undeclare()

    # receiving ---------------------------------------------------------------------------------
    def subscribe(self, keyexpr: str, callback: Callable[[str, bytes], None]):
        """Declare a subscriber; callback(key, payload) runs on a zenoh thread (keep it tiny).
        Guarded: a payload over MAX_MESSAGE_BYTES is dropped before decoding, and an exception in
        the callback is logged with the key and counted, never raised into zenoh."""
        guarded = guard(callback, self.faults)

        def deliver(sample) -> None:
            key = str(sample.key_expr)
            if self.faults.fits(key, len(sample.payload)):  # judged before the payload is copied
                guarded(key, sample.payload.to_bytes())

        sub = self.session.declare_subscriber(keyexpr, deliver)
        self._handles.append(sub)
        return sub

    def subscribe_pull(self, keyexpr: str, capacity: int = 256):
        """A latest-only stream subscriber: samples wait in a zenoh ring channel (the oldest are
        dropped when it is full, never blocking zenoh) until ``drain`` pulls them; no Python
        callback or thread hand-off per message."""
        sub = self.session.declare_subscriber(keyexpr, zenoh.handlers.RingChannel(capacity))
        self._handles.append(sub)
        return sub

    def drain(self, sub, limit: int = 10_000) -> list[tuple[str, bytes]]:
        """Every (key, payload) waiting in a pull subscriber, oldest first (oversized ones dropped)."""
        out = []
        for _ in range(limit):
            sample = sub.try_recv()
            if sample is None:
                break
            key, payload = str(sample.key_expr), sample.payload
            if self.faults.fits(key, len(payload)):  # judged before the payload is copied
                out.append((key, payload.to_bytes()))
        return out

    def subscribe_queue(self, keyexpr: str, q: queue.SimpleQueue | queue.Queue) -> object:
        """Deliver (key, payload) tuples into a queue."""
        return self.subscribe(keyexpr, lambda k, p: q.put((k, p)))

    def unsubscribe(self, handle) -> None:
        if handle in self._handles:
            self._handles.remove(handle)
        handle.undeclare()

    def token(self, keyexpr: str):
        tok = self.session.liveliness().declare_token(keyexpr)
        self._handles.append(tok)
        return tok

    def watch_alive(self, keyexpr: str, callback: Callable[[str, bool], None]):
        """callback(key, alive) for every liveliness token matching keyexpr, present ones first."""
        sub = self.session.liveliness().declare_subscriber(
            keyexpr, lambda s: callback(str(s.key_expr), s.kind == zenoh.SampleKind.PUT), history=True
        )
        self._handles.append(sub)
        return sub

    def alive_now(self, keyexpr: str, timeout_s: float = 1.0) -> list[str]:
        """The liveliness tokens matching keyexpr right now."""
        return [
            str(r.ok.key_expr) for r in self.session.liveliness().get(keyexpr, timeout=timeout_s) if r.ok is not None
        ]

    def serve(self, keyexpr: str, q: queue.SimpleQueue | queue.Queue):
        """Declare a queryable that hands each zenoh.Query to a queue (reply from the main loop,
        then ``query.drop()``)."""
        qab = self.session.declare_queryable(keyexpr, lambda query: q.put(query))
        self._handles.append(qab)
        return qab

    def query(
        self, selector: str, payload: bytes | None = None, timeout_s: float = 10.0
    ) -> list[tuple[str, bytes | None, str | None]]:
        """Send a query; [(key, payload, error)] of the replies received within timeout_s."""
        out: list[tuple[str, bytes | None, str | None]] = []
        for reply in self.session.get(selector, payload=payload, timeout=timeout_s):
            if reply.ok is not None:
                out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes(), None))
            elif reply.err is not None:
                out.append(("", None, reply.err.payload.to_bytes().decode("utf-8", "replace")))
        return out

    def close(self) -> None:
        for h in reversed(self._handles):
            try:
                h.undeclare()
            except Exception:  # already undeclared or session closing: nothing left to release
                pass
        self._handles.clear()
        with self._lock:
            pubs = list(self._publishers.values())
            self._publishers.clear()
        for p in pubs:
            try:
                p.undeclare()
            except Exception:
                pass
        self.session.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class WarnOnce:
    """Log a warning the first time a key (or other topic) misbehaves, then stay quiet about it."""

    def __init__(self, logger: logging.Logger):
        self.log = logger
        self._seen: set[str] = set()

    def __call__(self, topic: str, message: str) -> None:
        if topic not in self._seen:
            self._seen.add(topic)
            self.log.warning(message)


def answers(bus, selector: str, expect, warn: WarnOnce, timeout_s: float = 2.0) -> list:
    """[(key, message)] of the replies to one query that decode as ``expect`` (error replies and
    bad payloads dropped, the latter warned once per key)."""
    out = []
    for key, payload, _err in bus.query(selector, timeout_s=timeout_s):
        msg = None if payload is None else decode_or_warn(payload, key, expect, warn)
        if msg is not None:
            out.append((key, msg))
    return out


def robot_states(bus, keys, warn: WarnOnce, timeout_s: float = 2.0) -> dict:
    """{id: wire.Status} of every live robot of a swarm (``keys``); a reply that speaks for
    another robot than its key names is dropped."""
    return {
        st.id: st
        for key, st in answers(bus, keys.all_states(), wire.Status, warn, timeout_s)
        if keys.speaks_for(key, st.id)
    }


def decode_or_warn(payload: bytes, key: str, expect, warn: WarnOnce):
    """The decoded message, or None after warning once for this key (bad input is dropped)."""
    try:
        return wire.decode(payload, key, expect)
    except WireError as e:
        warn(key, f"dropped a bad message: {e}")
        return None
