"""lcv view through real processes: a Foxglove WebSocket client (the protocol's own handshake:
subprotocol foxglove.sdk.v1, the SDK's name for foxglove.websocket.v1; serverInfo, advertise,
subscribe, binary message data) receives the running swarm's poses, decoded with the schema the
server advertised."""

from __future__ import annotations

import base64
import json
import os
import signal
import struct
import subprocess
import sys
import time

import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from websockets.sync.client import connect

from lcv import tasks
from lcv.deploy.local import LocalSwarm

pytestmark = pytest.mark.slow


def decoder(channel: dict):
    """A protobuf message class from an advertised channel's FileDescriptorSet."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


def test_a_foxglove_client_receives_the_running_swarms_poses(tmp_path):
    task = tasks.get("antipodal")
    with LocalSwarm(
        task, realtime=True, world_args=("--duration", "40"), log_dir=tmp_path / "logs", say=lambda *a, **k: None
    ) as swarm:
        view = subprocess.Popen(
            [sys.executable, "-m", "lcv", "view", "--swarm", swarm.swarm, "--port", "0", "--duration", "30"],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        try:
            line = view.stdout.readline()
            assert "Foxglove: open ws://127.0.0.1:" in line, line + view.stdout.read()
            url = line.split("open ")[1].split()[0]
            with connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], open_timeout=10) as ws:
                assert ws.subprotocol == "foxglove.sdk.v1"
                channels: dict = {}
                deadline = time.monotonic() + 20
                while "/lcv/poses" not in channels or "/lcv/scene" not in channels:
                    assert time.monotonic() < deadline, channels
                    msg = json.loads(ws.recv(timeout=10))
                    if msg["op"] == "advertise":
                        channels.update({c["topic"]: c for c in msg["channels"]})
                    elif msg["op"] == "serverInfo":
                        assert msg["name"] == f"lcv {swarm.swarm}"
                poses = channels["/lcv/poses"]
                assert poses["schemaName"] == "foxglove.PosesInFrame" and poses["encoding"] == "protobuf"
                assert channels["/lcv/scene"]["schemaName"] == "foxglove.SceneUpdate"
                ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": poses["id"]}]}))
                PosesInFrame = decoder(poses)
                got = []
                while len(got) < 5:
                    assert time.monotonic() < deadline + 10
                    data = ws.recv(timeout=10)
                    if isinstance(data, bytes) and data[0] == 0x01:  # message data
                        sub_id, log_time = struct.unpack_from("<IQ", data, 1)
                        assert sub_id == 7
                        got.append((log_time, PosesInFrame.FromString(data[13:])))
            assert all(a[0] <= b[0] for a, b in zip(got, got[1:]))
            last = got[-1][1]
            assert last.frame_id == "task" and len(last.poses) == 4
            radii = [(p.position.x**2 + p.position.y**2) ** 0.5 for p in last.poses]
            assert all(r <= 10.5 for r in radii) and max(radii) > 1.0  # on the swap, from the circle of 10 m
        finally:
            if view.poll() is None:
                os.killpg(view.pid, signal.SIGTERM)
            view.wait(timeout=10)
