"""A NatNet server (OptiTrack Motive's streaming protocol) in plain Python, for the lab in a box:
the world's real motion-capture client (``motioncapture``'s optitrack backend) connects to it
exactly as it would to Motive.

What the client does (libmotioncapture ``src/optitrack.cpp``, read with the search tool): it
sends NAT_CONNECT (id 0) to the command port (1510) and reads a server-info reply (id 1: name,
versions, clock frequency, data port, multicast flag); sends NAT_REQUEST_MODELDEF (4) and reads
the rigid-body definitions (id 5); then reads frames (id 7) on the data port. Unicast here: the
server sends each frame to every client that connected, at its address and the data port. Only
rigid bodies whose tracking-valid flag (bit 0 of their params) is set are reported, so clearing
it is an occlusion. Little endian throughout; NatNet 3.1 layout (no per-section byte counts).
"""

from __future__ import annotations

import logging
import socket
import struct
import threading
from dataclasses import dataclass

log = logging.getLogger("lcv.lab")

NAT_CONNECT, NAT_SERVERINFO, NAT_REQUEST_MODELDEF, NAT_MODELDEF, NAT_FRAMEOFDATA = 0, 1, 4, 5, 7
VERSION = (3, 1, 0, 0)
CLOCK_HZ = 10_000_000  # the server's high-resolution clock [ticks/s]


@dataclass
class BodyFrame:
    """One rigid body in one frame: id, position (x, y, z) [m], quaternion (x, y, z, w), tracked."""

    id: int
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]
    tracked: bool = True


def server_info(data_port: int) -> bytes:
    """The NAT_SERVERINFO reply (the client reads it into a 283-byte struct; unicast)."""
    name = b"lcv lab in a box".ljust(256, b"\0")
    body = name + bytes(VERSION) + bytes(VERSION) + struct.pack("<QHB4s", CLOCK_HZ, data_port, 0, bytes(4))
    return struct.pack("<HH", NAT_SERVERINFO, len(body)) + body


def model_def(bodies: dict[int, str]) -> bytes:
    """The NAT_MODELDEF reply: one rigid-body description per body (id -> name), no markers."""
    body = struct.pack("<i", len(bodies))
    for rb_id, name in bodies.items():
        body += struct.pack("<i", 1) + name.encode() + b"\0" + struct.pack("<iifffi", rb_id, -1, 0, 0, 0, 0)
    return struct.pack("<HH", NAT_MODELDEF, len(body)) + body


def frame(number: int, bodies: list[BodyFrame], stamp_ticks: int) -> bytes:
    """A NAT_FRAMEOFDATA packet (NatNet 3.1): no markers, skeletons, force plates or devices."""
    body = struct.pack("<iii", number, 0, 0) + struct.pack("<i", len(bodies))
    for b in bodies:
        body += struct.pack("<i3f4ffh", b.id, *b.position, *b.quaternion, 0.0, 1 if b.tracked else 0)
    body += struct.pack("<iiii", 0, 0, 0, 0)  # skeletons, labeled markers, force plates, devices
    body += struct.pack("<IId", 0, 0, stamp_ticks / CLOCK_HZ)  # timecode, subframe, timestamp [s]
    body += struct.pack("<QQQh", stamp_ticks, stamp_ticks, stamp_ticks, 0)  # exposure, received, sent; params
    return struct.pack("<HH", NAT_FRAMEOFDATA, len(body)) + body


class NatNetServer:
    """Answers NatNet clients on ``host:command_port`` and streams frames to them."""

    def __init__(self, bodies: dict[int, str], host: str = "127.0.0.1", command_port: int = 1510):
        self.bodies = dict(bodies)
        self.cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.cmd.bind((host, command_port))
        self.command_port = self.cmd.getsockname()[1]
        self.data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.data.bind((host, 0))
        self.data_port = _free_udp_port(host)
        self.clients: set[str] = set()
        self._number = 0
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._serve, name="natnet-command", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            try:
                packet, addr = self.cmd.recvfrom(65536)
            except OSError:  # closed
                return
            if len(packet) < 4:
                continue
            (message,) = struct.unpack_from("<H", packet)
            if message == NAT_CONNECT:
                with self._lock:
                    self.clients.add(addr[0])
                log.info("NatNet client %s:%d connected", *addr)
                self.cmd.sendto(server_info(self.data_port), addr)
            elif message == NAT_REQUEST_MODELDEF:
                self.cmd.sendto(model_def(self.bodies), addr)

    def send(self, bodies: list[BodyFrame], stamp_ticks: int) -> None:
        """One frame to every connected client."""
        self._number += 1
        packet = frame(self._number, bodies, stamp_ticks)
        with self._lock:
            clients = list(self.clients)
        for host in clients:
            try:
                self.data.sendto(packet, (host, self.data_port))
            except OSError as e:
                log.warning("NatNet frame to %s failed: %s", host, e)

    def close(self) -> None:
        self.cmd.close()
        self.data.close()


def _free_udp_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]
