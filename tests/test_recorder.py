"""The recorder on a slow disk: a flush hands the fsync to the recorder's own thread, so no tick
waits for the disk, and closing still syncs everything."""

from __future__ import annotations

import os
import threading

import numpy as np

from lcv.world import recording
from lcv.world.recording import Recorder, read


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
