"""The Crazyflie driver against a stub link: cflib's own commanders build the packets, the stub
records them, the test decodes them as the firmware would (CRTP port, channel, struct layout)."""

from __future__ import annotations

import struct
import time

import pytest
from cflib.crazyflie.commander import Commander
from cflib.crazyflie.high_level_commander import HighLevelCommander
from cflib.crazyflie.supervisor import Supervisor
from cflib.crtp.crtpstack import CRTPPort

from lcv import wire
from lcv.agent.drivers import CrazyflieDriver
from lcv.inventory import DriverSpec

TYPE_VELOCITY_WORLD = 8  # the generic commander's velocity-world setpoint (CRTP protocol 9 and later)
TYPE_META_NOTIFY_SETPOINT_STOP = 0
HL_TAKEOFF_2, HL_LAND_2 = 7, 8  # high-level commander command ids


class StubLink:
    """A linked Crazyflie as cflib's commanders see it: send_packet records, the platform says
    which CRTP protocol version the firmware speaks."""

    class Platform:
        def get_protocol_version(self):
            return 12  # a current firmware (the supervisor subsystem needs 12)

    def __init__(self):
        self.packets: list = []
        self.platform = self.Platform()
        self.commander = Commander(self)
        self.high_level_commander = HighLevelCommander(self)
        self.supervisor = Supervisor(self)
        self.closed = False

    def send_packet(self, pk):
        self.packets.append((pk.port, pk.channel, bytes(pk.data)))

    def add_port_callback(self, port, cb):
        pass

    def close_link(self):
        self.closed = True

    def kinds(self):
        out = []
        for port, channel, data in self.packets:
            if port == CRTPPort.SETPOINT_HL:
                out.append({HL_TAKEOFF_2: "takeoff", HL_LAND_2: "land"}.get(data[0], f"hl{data[0]}"))
            elif port == CRTPPort.COMMANDER_GENERIC and channel == 0 and data[0] == TYPE_VELOCITY_WORLD:
                out.append("velocity")
            elif port == CRTPPort.COMMANDER_GENERIC and channel == 1 and data[0] == TYPE_META_NOTIFY_SETPOINT_STOP:
                out.append("notify-stop")
            elif port == CRTPPort.SUPERVISOR:
                out.append("emergency-stop")
            else:
                out.append(f"port{port}/{channel}")
        return out


def command(vx, vy):
    return wire.Command(id="cf1", episode="e", tick=1, vel=(vx, vy), version=0, stamp=0.0, realtime=True)


def test_takeoff_stream_land():
    link = StubLink()
    spec = DriverSpec(
        kind="crazyflie", uri="radio://0/80/2M/E7E7E7E7E7", rate_hz=100, height_m=0.4, takeoff_s=0.1, land_s=0.02
    )
    d = CrazyflieDriver("cf1", spec, stale_s=0.3, cf=link)
    d.start()
    time.sleep(0.05)
    assert link.packets == []  # no command yet: it stays on the ground
    for _ in range(20):
        d.send(command(0.2, -0.1), None)
        time.sleep(0.01)
    d.close()
    kinds = link.kinds()
    assert kinds[0] == "takeoff" and "velocity" in kinds and kinds[-2:] == ["notify-stop", "land"]
    takeoff = next(data for port, _, data in link.packets if port == CRTPPort.SETPOINT_HL)
    _, group, height, yaw, use_yaw, duration = struct.unpack("<BBff?f", takeoff)
    assert (height, duration) == pytest.approx((0.4, 0.1))
    vel = [
        struct.unpack("<Bffff", data)
        for port, ch, data in link.packets
        if port == CRTPPort.COMMANDER_GENERIC and ch == 0
    ]
    assert vel[-1][1:] == pytest.approx((0.2, -0.1, 0.0, 0.0))  # world-frame vx, vy; hold height, no yaw
    land = [data for port, _, data in link.packets if port == CRTPPort.SETPOINT_HL][-1]
    assert struct.unpack("<BBff?f", land)[2] == pytest.approx(0.0)
    assert link.closed


def test_emergency_stop_cuts_the_motors_and_latches():
    link = StubLink()
    d = CrazyflieDriver(
        "cf1", DriverSpec(kind="crazyflie", uri="radio://x", rate_hz=100, takeoff_s=0.03), stale_s=0.3, cf=link
    )
    d.start()
    for _ in range(10):
        d.send(command(0.1, 0.0), None)
        time.sleep(0.01)
    d.estop()
    n = len(link.packets)
    for _ in range(10):  # commands after the e-stop: nothing reaches the motors
        d.send(command(0.1, 0.0), None)
        time.sleep(0.01)
    d.close()
    kinds = link.kinds()
    assert kinds[n - 1] == "emergency-stop"
    assert link.kinds()[n:] == []  # no setpoint, no landing: a cut Crazyflie stays cut until a person re-arms it
