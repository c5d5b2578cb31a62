"""Zenoh configuration, in one place.

Topology (DESIGN.md): a star. The world process is a Zenoh *router* listening on an endpoint;
agents, the tuner and tools are *clients* connected to it. A full peer mesh of many processes
burns the CPU while idle and loses messages. Multicast scouting and gossip are always off unless
asked for, so nothing scouts out of the real network interface.
"""

from __future__ import annotations

import json
import socket
from dataclasses import dataclass

import zenoh

from lcv.errors import UserError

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
