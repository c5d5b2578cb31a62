"""Zenoh sessions, configured in one place.

Topology (DESIGN.md): a star. The world process is a Zenoh *router* listening on an endpoint;
agents, the tuner and tools are *clients* connected to it. A full peer mesh of many processes
burns the CPU while idle and loses messages. Multicast scouting and gossip are always off unless
asked for, so nothing scouts out of the real network interface.
"""

from __future__ import annotations

import json
import logging
import queue
import signal
import socket
import sys
import threading
import uuid
from dataclasses import dataclass, field
from typing import Callable

import zenoh

from lcv import wire
from lcv.errors import UserError, WireError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
MODES = ("router", "peer", "client")


@dataclass(frozen=True)
class ZenohOptions:
    """How to join the swarm's Zenoh network.

    mode: router (the world), client (agents, tools) or peer.
    listen / connect: endpoints such as ``tcp/127.0.0.1:7447``.
    scouting: enable multicast scouting and gossip (off by default; never in tests).
    config_file: a Zenoh JSON5 config to start from (e.g. for TLS and ACLs); flags override it.
    """

    mode: str = "client"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    scouting: bool = False
    config_file: str | None = None

    def config(self) -> zenoh.Config:
        if self.mode not in MODES:
            raise UserError(f"zenoh mode {self.mode!r}: choose one of {', '.join(MODES)}")
        try:
            conf = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        except Exception as e:  # zenoh raises its own error type with the parser's message
            raise UserError(f"{self.config_file}: invalid Zenoh config: {e}") from None
        conf.insert_json5("mode", json.dumps(self.mode))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if not self.scouting:
            conf.insert_json5("scouting/multicast/enabled", "false")
            conf.insert_json5("scouting/gossip/enabled", "false")
        return conf


def add_zenoh_arguments(p, mode: str = "client") -> None:
    """The Zenoh flags every role accepts."""
    g = p.add_argument_group("zenoh")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help=f"endpoint to connect to (default for clients: {DEFAULT_ENDPOINT})")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help=f"endpoint to listen on (default for the world/router: {DEFAULT_ENDPOINT})")
    g.add_argument("--zenoh-mode", choices=MODES, default=mode, help=f"zenoh mode (default {mode})")
    g.add_argument("--zenoh-config", metavar="FILE.json5", help="Zenoh config file (TLS, ACL, ...)")
    g.add_argument("--scouting", action="store_true",
                   help="enable multicast scouting and gossip (off by default)")


def options_from_args(args) -> ZenohOptions:
    listen, connect = tuple(args.listen), tuple(args.connect)
    if args.zenoh_mode == "router" and not listen and not args.zenoh_config:
        listen = (DEFAULT_ENDPOINT,)
    if args.zenoh_mode != "router" and not connect and not args.zenoh_config and not args.scouting:
        connect = (DEFAULT_ENDPOINT,)
    return ZenohOptions(mode=args.zenoh_mode, listen=listen, connect=connect,
                        scouting=args.scouting, config_file=args.zenoh_config)


def free_endpoint(host: str = "127.0.0.1") -> str:
    """A TCP endpoint on a port that is free now (for local launches and tests)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


class Bus:
    """A Zenoh session with the few operations the roles need. Callbacks only hand data over
    (a queue put or a dict write); they never block and never call zenoh. Every declared entity
    is undeclared on close, so a process never hangs at exit."""

    def __init__(self, options: ZenohOptions):
        self.session = zenoh.open(options.config())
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
                pub = self.session.declare_publisher(key, congestion_control=cc, priority=prio,
                                                     express=False)
                self._publishers[key] = pub
            return pub

    def put(self, key: str, payload: bytes, reliable: bool = True) -> None:
        self.publisher(key, reliable).put(payload)

    def forget_publisher(self, key: str) -> None:
        with self._lock:
            pub = self._publishers.pop(key, None)
        if pub is not None:
            pub.undeclare()

    # receiving ---------------------------------------------------------------------------------
    def subscribe(self, keyexpr: str, callback: Callable[[str, bytes], None]):
        """Declare a subscriber; callback(key, payload) runs on a zenoh thread (keep it tiny)."""
        sub = self.session.declare_subscriber(
            keyexpr, lambda s: callback(str(s.key_expr), s.payload.to_bytes()))
        self._handles.append(sub)
        return sub

    def subscribe_pull(self, keyexpr: str, capacity: int = 256):
        """A latest-only stream subscriber: samples wait in a zenoh ring channel (the oldest are
        dropped when it is full, never blocking zenoh) until ``drain`` pulls them; no Python
        callback or thread hand-off per message."""
        sub = self.session.declare_subscriber(keyexpr, zenoh.handlers.RingChannel(capacity))
        self._handles.append(sub)
        return sub

    @staticmethod
    def drain(sub, limit: int = 10_000) -> list[tuple[str, bytes]]:
        """Every (key, payload) waiting in a pull subscriber, oldest first."""
        out = []
        for _ in range(limit):
            sample = sub.try_recv()
            if sample is None:
                break
            out.append((str(sample.key_expr), sample.payload.to_bytes()))
        return out

    def subscribe_queue(self, keyexpr: str, q: "queue.Queue") -> object:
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
            keyexpr, lambda s: callback(str(s.key_expr), s.kind == zenoh.SampleKind.PUT), history=True)
        self._handles.append(sub)
        return sub

    def serve(self, keyexpr: str, q: "queue.Queue"):
        """Declare a queryable that hands each zenoh.Query to a queue (reply from the main loop,
        then ``query.drop()``)."""
        qab = self.session.declare_queryable(keyexpr, lambda query: q.put(query))
        self._handles.append(qab)
        return qab

    def query(self, selector: str, payload: bytes | None = None, timeout_s: float = 10.0) -> list[tuple[str, bytes | None, str | None]]:
        """Send a query; [(key, payload, error)] of the replies received within timeout_s."""
        out = []
        for reply in self.session.get(selector, payload=payload, timeout=timeout_s):
            if reply.ok is not None:
                out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes(), None))
            else:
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


@dataclass
class StopFlag:
    """Set by SIGINT / SIGTERM; main loops poll ``stop.is_set()`` or wait on it."""

    event: threading.Event = field(default_factory=threading.Event)

    def install(self) -> "StopFlag":
        def handler(signum, frame):
            self.event.set()
        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)
        return self

    def is_set(self) -> bool:
        return self.event.is_set()

    def wait(self, timeout: float) -> bool:
        return self.event.wait(timeout)

    def set(self) -> None:
        self.event.set()


def instance_id() -> str:
    """A short id telling one run of a process from a restart of the same robot."""
    return uuid.uuid4().hex[:12]


def setup_logging(name: str, verbose: bool) -> None:
    """One-line log records on stderr, tagged with the process role (``agent[r3]``, ``world``)."""
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, stream=sys.stderr,
                        format=f"%(asctime)s {name} %(levelname)s %(message)s", datefmt="%H:%M:%S")


class WarnOnce:
    """Log a warning the first time a key (or other topic) misbehaves, then stay quiet about it."""

    def __init__(self, logger: logging.Logger):
        self.log, self._seen = logger, set()

    def __call__(self, topic: str, message: str) -> None:
        if topic not in self._seen:
            self._seen.add(topic)
            self.log.warning(message)


def decode_or_warn(payload: bytes, key: str, expect, warn: WarnOnce):
    """The decoded message, or None after warning once for this key (bad input is dropped)."""
    try:
        return wire.decode(payload, key, expect)
    except WireError as e:
        warn(key, f"dropped a bad message: {e}")
        return None
