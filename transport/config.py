"""Zenoh configuration, in one place.

Topology (DESIGN.md): a star. The world process is a Zenoh *router* listening on an endpoint;
agents, the tuner and tools are *clients* connected to it. A full peer mesh of many processes
burns the CPU while idle and loses messages. Multicast scouting and gossip are always off unless
asked for, so nothing scouts out of the real network interface.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import zenoh

from lcv.errors import UserError

from .pki import Identity

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_TLS_ENDPOINT = "tls/127.0.0.1:7447"
MODES = ("router", "peer", "client")
IDENTITY_ENV = "LCV_IDENTITY"
log = logging.getLogger("lcv.transport")


@dataclass(frozen=True)
class ZenohOptions:
    """How to join the swarm's Zenoh network.

    mode: router (the world), client (agents, tools) or peer.
    listen / connect: endpoints such as ``tcp/127.0.0.1:7447``.
    scouting: enable multicast scouting and gossip (off by default; never in tests).
    config_file: a Zenoh JSON5 config to start from; flags override it.
    identity: this participant's certificate and key: mutual TLS on every link (every endpoint
    must be ``tls/``); clients check that the router's certificate names its host.
    acl: the router's access-control rules (``transport.trust.acl``).
    """

    mode: str = "client"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    scouting: bool = False
    config_file: str | None = None
    identity: Identity | None = None
    acl: dict | None = None

    def config(self) -> zenoh.Config:
        if self.mode not in MODES:
            raise UserError(f"zenoh mode {self.mode!r}: choose one of {', '.join(MODES)}")
        try:
            conf = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        except Exception as e:  # zenoh raises its own error type with the parser's message
            raise UserError(f"{self.config_file}: invalid Zenoh config: {e}") from None
        conf.insert_json5("mode", json.dumps(self.mode))
        if not self.config_file:  # (a user's file decides for itself)
            # small payloads, mostly between hosts: zenoh's shared memory would only cost each
            # session its set-up (0.25 MB of a robot's memory, measured)
            conf.insert_json5("transport/shared_memory/enabled", "false")
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if not self.scouting:
            conf.insert_json5("scouting/multicast/enabled", "false")
            conf.insert_json5("scouting/gossip/enabled", "false")
        if self.identity is not None:
            plain = [ep for ep in self.listen + self.connect if not ep.startswith("tls/")]
            if plain:
                raise UserError(f"endpoint {plain[0]}: with an identity every endpoint is tls/HOST:PORT")
            i = self.identity
            tls = {
                "root_ca_certificate": str(i.ca),
                "enable_mtls": True,
                "verify_name_on_connect": True,
                "connect_private_key": str(i.key),
                "connect_certificate": str(i.cert),
            }
            if self.mode == "router":
                tls.update({"listen_private_key": str(i.key), "listen_certificate": str(i.cert)})
            conf.insert_json5("transport/link/tls", json.dumps(tls))
        if self.acl is not None:
            conf.insert_json5("access_control", json.dumps(self.acl))
        return conf


def add_zenoh_arguments(p, mode: str = "client") -> None:
    """The Zenoh flags every role accepts."""
    g = p.add_argument_group("zenoh")
    g.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"endpoint to connect to (default for clients: {DEFAULT_ENDPOINT})",
    )
    g.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"endpoint to listen on (default for the world/router: {DEFAULT_ENDPOINT})",
    )
    g.add_argument("--zenoh-mode", choices=MODES, default=mode, help=f"zenoh mode (default {mode})")
    g.add_argument("--zenoh-config", metavar="FILE.json5", help="Zenoh config file (TLS, ACL, ...)")
    g.add_argument("--scouting", action="store_true", help="enable multicast scouting and gossip (off by default)")
    g.add_argument(
        "--identity",
        metavar="DIR",
        default=os.environ.get(IDENTITY_ENV),
        help=f"this participant's identity folder from 'lcv pki init' (mutual TLS; also ${IDENTITY_ENV}). "
        "Tools find a swarm started on this machine, and their identity, by --swarm alone",
    )
    g.add_argument(
        "--insecure",
        action="store_true",
        help="plain TCP without identities: anyone who reaches the port can command the robots",
    )


def options_from_args(
    args, role: str | None = None, acl: dict | None = None, require_trust: bool = False
) -> ZenohOptions:
    """The Zenoh options of a command. Without --connect, --identity or --insecure, a tool
    (``role``: operator, observer, tuner) finds a swarm running on this machine by its name and
    joins it with that swarm's identity for its role. ``require_trust`` (the world, an agent):
    one of --identity and --insecure must be given; nothing runs insecure by accident."""
    listen, connect = tuple(args.listen), tuple(args.connect)
    identity = None
    if require_trust and not (args.identity or getattr(args, "insecure", False)):
        raise UserError(
            "no --identity: give this process its identity (lcv pki init DIR --robots ...; "
            "--identity DIR/NAME), or pass --insecure to run on plain TCP"
        )
    if getattr(args, "insecure", False):
        if args.identity:
            raise UserError("--insecure and --identity exclude each other")
        log.warning("insecure: plain TCP, no identities; anyone who reaches the port can command the robots")
    elif args.identity:
        identity = Identity.load(args.identity)
    elif role is not None and not connect and getattr(args, "swarm", None):
        from .trust import find_swarm, running_swarms

        entry = find_swarm(args.swarm)
        if entry is None:
            others = running_swarms()
            raise UserError(
                f"--swarm {args.swarm}: no swarm of that name is running on this machine"
                + (f" (running: {', '.join(others)})" if others else "")
                + "; for a swarm elsewhere pass --connect ENDPOINT (and --identity DIR)"
            )
        connect = (entry["endpoint"],)
        if entry.get("pki"):
            identity = Identity.load(Path(entry["pki"]) / role)
    default = DEFAULT_TLS_ENDPOINT if identity is not None else DEFAULT_ENDPOINT
    if args.zenoh_mode == "router" and not listen and not args.zenoh_config:
        listen = (default,)
    if args.zenoh_mode != "router" and not connect and not args.zenoh_config and not args.scouting:
        connect = (default,)
    return ZenohOptions(
        mode=args.zenoh_mode,
        listen=listen,
        connect=connect,
        scouting=args.scouting,
        config_file=args.zenoh_config,
        identity=identity,
        acl=acl if identity is not None and args.zenoh_mode == "router" else None,
    )


def free_endpoint(host: str = "127.0.0.1", scheme: str = "tcp") -> str:
    """An endpoint (``tcp`` or ``tls``) on a port that is free now (for local launches and tests)."""
    import socket  # here: a robot's agent never picks a port, and socket is 0.6 MB of its memory

    with socket.socket() as s:
        s.bind((host, 0))
        return f"{scheme}/{host}:{s.getsockname()[1]}"
