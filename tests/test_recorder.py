"""The recorder on a slow disk: a flush hands the fsync to the recorder's own thread, so no tick
waits for the disk, and closing still syncs everything."""

from __future__ import annotations

import os
import threading

import numpy as np

from lcv import tasks
from lcv.world import recording
from lcv.world.recording import Recorder, read
from tests.helpers import run_cli


def test_a_slow_fsync_holds_up_no_tick_and_close_syncs_everything(tmp_path, monkeypatch):
    real_fsync = os.fsync
    entered, release = threading.Event(), threading.Event()
    callers: list[str] = []

    def slow_fsync(fd: int) -> None:  # a disk that takes its time (up to 2 s) until released
        callers.append(threading.current_thread().name)
        entered.set()
        release.wait(2.0)
        real_fsync(fd)

    monkeypatch.setattr(recording.os, "fsync", slow_fsync)
    path = tmp_path / "run.mcap"
    rec = Recorder(path, {"task": "t"}, flush_s=0.0)  # a flush (and an fsync) with every record
    assert entered.wait(5.0)  # the first fsync has begun, and the disk stays busy until released
    pos = np.zeros((3, 2))
    for k in range(4):
        rec.tick(k, 0.1 * k, pos + k, pos, {}, {"cost": float(k)})
    assert not release.is_set()  # the ticks are done while the disk is still busy
    assert set(callers) == {"recording-fsync"}  # and no tick called fsync itself
    release.set()
    rec.close({"ticks": 4})
    assert callers[-1] == threading.current_thread().name  # close syncs the end itself
    got = read(path)
    assert got.complete and got.tick.tolist() == [0, 1, 2, 3] and got.pos[-1].tolist() == (pos + 3).tolist()


def test_each_robots_pose_is_a_ros2_pose_stamped_that_ros_tools_decode(tmp_path):
    """The recording's /lcv/<id>/pose channels: geometry_msgs/msg/PoseStamped in CDR with the
    ros2msg schema, decoded by Foxglove's ROS 2 decoder (mcap-ros2-support) from the schema in the
    file and by rosbags' typestore from its own message definitions, to the recorded poses."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.typesys import Stores, get_typestore

    from lcv import tasks

    task = tasks.make("antipodal-lab", {})
    path = tmp_path / "rec.mcap"
    rec = Recorder(path, {"task": task.id}, task=task, ids=["r0", "r1"])
    poses = [np.array([[0.1 * k, 0.0], [1.0, -0.2 * k]]) for k in range(5)]
    yaws = np.array([0.3, -2.5])
    for k, pos in enumerate(poses):
        rec.tick(k, 0.1 * k, pos, np.zeros((2, 2)), {}, {}, yaw=yaws, log_ns=1_000_000_000 + k)
    rec.close()
    typestore = get_typestore(Stores.ROS2_JAZZY)
    seen = {"r0": [], "r1": []}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(topics=["/lcv/r0/pose", "/lcv/r1/pose"]):
            assert schema.name == "geometry_msgs/msg/PoseStamped" and channel.message_encoding == "cdr"
            theirs = typestore.deserialize_cdr(message.data, "geometry_msgs/msg/PoseStamped")
            for m in (decoded, theirs):
                assert m.header.frame_id == "world" and m.header.stamp.sec == 1
            rid = channel.topic.split("/")[2]
            p, q = theirs.pose.position, theirs.pose.orientation
            assert (decoded.pose.position.x, decoded.pose.orientation.z) == (p.x, q.z)
            seen[rid].append((p.x, p.y, p.z, 2 * np.arctan2(q.z, q.w)))
    for i, rid in enumerate(("r0", "r1")):
        got = np.array(seen[rid])
        assert np.allclose(got[:, :2], [pos[i] for pos in poses]) and np.allclose(got[:, 2], 0.0)
        assert np.allclose(got[:, 3], yaws[i])


def test_a_recording_torn_before_its_first_tick_reads_as_empty_and_lcv_report_says_so(tmp_path):
    """A world killed before its first tick leaves metadata and events: read() keeps them, with no
    tick (it used to fail reshaping nothing), and lcv report names the file."""
    task = tasks.get("antipodal")
    path = tmp_path / "torn.mcap"
    rec = Recorder(path, {"task": task.id}, flush_s=0.0, task=task, ids=["r0", "r1", "r2", "r3"])
    rec.event("estop", 0.0, engaged=True, reason="test")  # flushed at once (flush_s 0)
    rec.abandon()  # killed: no footer
    got = read(path)
    assert not got.complete and len(got.t) == 0 and got.pos.shape[0] == 0
    assert [e["kind"] for e in got.events] == ["estop"]
    r = run_cli("report", path, "--out", tmp_path / "rep")
    assert r.returncode == 2 and r.stderr.strip() == f"lcv: error: {path}: not an lcv recording, or it holds no tick"
