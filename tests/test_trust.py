"""Rogue peers against real swarms: with mutual TLS and the generated rules, nobody but a
participant's own identity speaks for it; with --insecure, the application's checks alone still
stop forged ids, speeds out of range, huge versions and controllers smuggled in episodes."""

from __future__ import annotations

import json
import os
import threading
import time

import numpy as np
import pytest
import zenoh

from lcv import tasks, wire
from lcv.deploy.estop import set_estop
from lcv.deploy.local import LocalSwarm
from lcv.deploy.params import robot_states
from lcv.errors import UserError
from lcv.transport import Bus, ZenohOptions, pki
from lcv.transport.pki import Identity
from tests.helpers import batch_positions, quiet, run_cli

pytestmark = pytest.mark.slow
TASK = tasks.get("antipodal")
MARK = "rogue"


def forged_messages(k, episode: str = "e") -> list[tuple[str, bytes]]:
    """What an attacker sends: commands and poses for another robot, the world's ticks, poses and
    episodes, the operator's parameters and e-stop."""
    fast = wire.Command(id="r0", episode=episode, tick=0, vel=(400.0, 0.0), version=0, stamp=0.0, realtime=False)
    # every forged message is recognisable (is_forged) so an observer can count what got through
    flee = {"max_speed_mps": 50.0, "P": (-TASK.preset.P_array).tolist()}
    return [
        (k.cmd_vel("r0"), wire.encode(fast)),
        (k.world_pose("r0"), wire.encode(wire.Pose(id="r0", stamp=1.0, pos=(100.0, 100.0), vel=(0.0, 0.0), group=0))),
        (
            k.robot_pose("r0", (0, 0)),
            wire.encode(wire.Pose(id="r0", stamp=1.0, pos=(0.1, 0.0), vel=(0.0, 0.0), group=0)),
        ),
        (k.params, wire.encode(wire.ParamsUpdate(version=2**62, controller=flee))),
        (k.robot_params("r0"), wire.encode(wire.ParamsUpdate(version=2**62 + 1, controller={"P": flee["P"]}))),
        (k.estop, wire.encode(wire.Estop(engaged=True, reason=MARK))),
        (
            k.episode,
            wire.encode(
                wire.Episode(
                    episode=MARK,
                    task=TASK.id,
                    order="sequential",
                    steps=5,
                    ids=("r0", "r1", "r2", "r3"),
                    controller=flee,
                    version=2**62,
                    realtime=False,
                    rate_hz=10.0,
                    scenario=TASK.scenario.to_json(),
                )
            ),
        ),
        (k.ready("r0"), wire.encode(wire.Ready(id="r0", episode=MARK, version=0, instance="x", error=MARK))),
    ]


def is_forged(key: str, payload: bytes) -> bool:
    """Whether a message seen on the wire is one of forged_messages'."""
    try:
        m = wire.decode(payload, key)
    except Exception:
        return False
    return (
        (isinstance(m, wire.Command) and m.vel == (400.0, 0.0))
        or (isinstance(m, wire.Pose) and m.pos in ((100.0, 100.0), (0.1, 0.0)))
        or (isinstance(m, wire.ParamsUpdate) and m.version >= 2**62)
        or (isinstance(m, wire.Estop) and m.reason == MARK)
        or (isinstance(m, (wire.Episode, wire.Ready)) and m.episode == MARK)
    )


def flood(bus: Bus, messages, stop: threading.Event, sent: list) -> None:
    while not stop.is_set():
        for key, payload in messages:
            bus.put(key, payload)
            sent.append(key)
        time.sleep(0.005)


def test_with_tls_a_robots_certificate_changes_nothing_of_other_robots_world_or_operator(tmp_path):
    with LocalSwarm(TASK, say=quiet, log_dir=tmp_path / "logs") as swarm:
        seen: list[str] = []
        with Bus(swarm.options("observer")) as watcher, Bus(swarm.options("robot-r1")) as rogue:
            watcher.subscribe(swarm.keys.everything, lambda k, p: seen.append(k) if is_forged(k, p) else None)
            stop, sent = threading.Event(), []
            t = threading.Thread(target=flood, args=(rogue, forged_messages(swarm.keys), stop, sent))
            t.start()
            try:
                time.sleep(0.5)
                reply = swarm.run_episode(order="sequential", steps=100)
            finally:
                stop.set()
                t.join(timeout=10)
            assert reply.ok, reply.error
            # the recorded trajectory is bit for bit the undisturbed batch engine's
            np.testing.assert_array_equal(reply.pos, batch_positions(TASK, "sequential", 0, 100))
            states = robot_states(watcher, swarm.keys)
            assert sorted(states) == list(swarm.ids)
            assert all(st.version < 2**62 and not st.estopped for st in states.values()), states
            assert len(sent) > 100 and seen == [], f"{len(seen)} of {len(sent)} forged messages got through"


def test_without_a_certificate_or_with_another_authoritys_nobody_gets_in(tmp_path):
    other = tmp_path / "other-ca"
    pki.init(other, ["r0"])
    with LocalSwarm(TASK, say=quiet, log_dir=tmp_path / "logs") as swarm:
        plain = swarm.endpoint.replace("tls/", "tcp/")
        with pytest.raises(zenoh.ZError):
            zenoh.open(ZenohOptions(mode="client", connect=(plain,)).config())
        impostor = ZenohOptions(mode="client", connect=(swarm.endpoint,), identity=Identity.load(other / "operator"))
        with pytest.raises(zenoh.ZError):
            zenoh.open(impostor.config())
        assert swarm.run_episode(steps=20).ok


def test_with_tls_only_the_operator_releases_a_latched_estop(tmp_path):
    out = tmp_path / "rt"
    with LocalSwarm(
        TASK, say=quiet, realtime=True, log_dir=tmp_path / "logs", world_args=("--duration", "30", "--out", str(out))
    ) as swarm:
        with Bus(swarm.options("operator")) as op, Bus(swarm.options("robot-r2")) as rogue:
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and not all(s.episode for s in robot_states(op, swarm.keys).values()):
                time.sleep(0.1)
            r = set_estop(op, swarm.swarm, True, "test")
            assert sorted(r["confirmed"]) == list(swarm.ids)
            assert max(r["confirmed"].values()) < 1.0
            for _ in range(20):
                rogue.put(swarm.keys.estop, wire.encode(wire.Estop(engaged=False, reason=MARK)))
            time.sleep(0.5)
            assert all(s.estopped for s in robot_states(op, swarm.keys).values())
            # a robot restarted while the e-stop is engaged starts stopped
            swarm.kill("r3")
            swarm.procs["r3"].wait(timeout=5)
            swarm.start_agent("r3")
            swarm.wait_alive(["r3"], deadline=time.monotonic() + 30)
            time.sleep(0.5)
            assert robot_states(op, swarm.keys)["r3"].estopped
            released = set_estop(op, swarm.swarm, False, "clear")
            assert sorted(released["confirmed"]) == list(swarm.ids)
            swarm.kill("world", 15)
            swarm.procs["world"].wait(timeout=20)


def test_insecure_the_application_checks_still_stop_forgeries(tmp_path):
    out = tmp_path / "rt"
    with LocalSwarm(
        TASK,
        say=quiet,
        realtime=True,
        secure=False,
        log_dir=tmp_path / "logs",
        world_args=("--duration", "6", "--out", str(out)),
    ) as swarm:
        with Bus(swarm.options("operator")) as rogue:
            time.sleep(1.5)
            k = swarm.keys
            episode = [wire.decode(p, key, wire.Episode) for key, p in _next_on(rogue, k.episode)][0].episode
            fast = wire.Command(id="r0", episode=episode, tick=1, vel=(400.0, 0.0), version=0, stamp=0.0, realtime=True)
            other = wire.Command(id="r1", episode=episode, tick=1, vel=(3.0, 4.0), version=0, stamp=0.0, realtime=True)
            for _ in range(30):
                rogue.put(k.cmd_vel("r0"), wire.encode(fast))  # out of range
                rogue.put(k.cmd_vel("r0"), wire.encode(other))  # speaks for r1 on r0's key
                rogue.put(
                    k.params,
                    wire.msgpack.packb(
                        {"schema": wire.SCHEMA, "type": "params", "version": 2**64 - 1, "controller": {"P": [[1.0]]}}
                    ),
                )
                rogue.put(k.episode, dict(forged_messages(k, episode))[k.episode])  # a 50 m/s controller
                time.sleep(0.05)
            assert sorted(robot_states(rogue, k)) == list(swarm.ids)  # every robot outlived the forgeries
            assert swarm.procs["world"].wait(timeout=20) == 0
    data = json.loads((out / "result.json").read_text())
    rejected = data["rejected_commands"]
    assert rejected.get(k.cmd_vel("r0"), 0) >= 50, rejected
    rec = np.load(out / "recording.npz")
    speed = np.linalg.norm(np.diff(rec["pos"], axis=0), axis=-1) / TASK.dt_s
    assert speed.max() <= TASK.max_speed_mps * (1 + 1e-9)
    logs = "".join((tmp_path / "logs" / f"{n}.log").read_text() for n in swarm.procs)
    assert "Traceback" not in logs
    assert "rejected episode rogue" in logs and "exceeds this robot's limit" in logs


def _next_on(bus: Bus, key: str, timeout_s: float = 5.0) -> list[tuple[str, bytes]]:
    got: list = []
    sub = bus.subscribe(key, lambda k, p: got.append((k, p)))
    deadline = time.monotonic() + timeout_s
    while not got and time.monotonic() < deadline:
        time.sleep(0.02)
    bus.unsubscribe(sub)
    return got


def test_pki_init_makes_keys_only_their_owner_reads_and_is_idempotent(tmp_path):
    r = run_cli("pki", "init", tmp_path / "p", "--robots", "r0,r1")
    assert r.returncode == 0, r.stderr
    again = run_cli("pki", "init", tmp_path / "p", "--robots", "r0,r1,r2")
    assert "made robot-r2" in again.stdout
    for key in (tmp_path / "p").rglob("*.key"):
        assert key.stat().st_mode & 0o777 == 0o600
    for key in (tmp_path / "p").rglob("key.pem"):
        assert key.stat().st_mode & 0o777 == 0o600
    assert Identity.load(tmp_path / "p" / "robot-r2").name == "robot-r2"
    (tmp_path / "p" / "robot-r0" / "key.pem").chmod(0o644)
    with pytest.raises(Exception, match="readable by others"):
        Identity.load(tmp_path / "p" / "robot-r0")


def test_a_second_process_advertising_a_live_swarms_name_is_refused(tmp_path):
    """Two worlds (or a world and a replay) of one name on one machine: the second is refused,
    and the first stays found."""
    from lcv.transport.trust import find_swarm, register_swarm, swarm_dir, unregister_swarm

    first = register_swarm("advertised", "tcp/127.0.0.1:1", None, os.getpid())
    try:
        with pytest.raises(UserError, match="swarm 'advertised' is already running on this machine"):
            register_swarm("advertised", "tcp/127.0.0.1:2", None, os.getppid())
        assert find_swarm("advertised")["endpoint"] == "tcp/127.0.0.1:1"
    finally:
        unregister_swarm(first)
    assert not swarm_dir("advertised").exists()


def test_a_state_folder_that_cannot_be_locked_still_launches_and_says_so(monkeypatch, caplog):
    """Some NFS homes have no locks (ENOLCK): the launch goes on, with a warning."""
    import errno
    import fcntl

    from lcv.transport.trust import claim_swarm, release_swarm, swarm_dir

    def no_locks(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_locks)
    with caplog.at_level("WARNING", logger="lcv.transport"):
        claim = claim_swarm("nolocks")
    assert "a second launch of swarm 'nolocks' would not be refused" in caplog.text
    release_swarm("nolocks", claim)
    assert not swarm_dir("nolocks").exists()


class Killed(Exception):
    """Stands for a SIGKILL landing in pki.init."""


def test_a_pki_init_killed_before_any_file_is_completed_by_the_next(tmp_path, monkeypatch):
    """Every file is written whole and renamed into place, a certificate after its key and
    authority: whichever write a kill stops, the next init makes every identity whole."""
    from lcv import files

    real_stage = files.stage_file
    names = sorted([*pki.ROLES, "robot-r0", "robot-r1"])
    for kill_at in range(2 + 3 * len(names)):  # the authority's pair, then key, ca, cert of each
        staged: list = []

        def dying(path, data, mode=None, staged=staged, kill_at=kill_at):
            if len(staged) == kill_at:
                raise Killed(path)
            staged.append(path)
            return real_stage(path, data, mode)

        folder = tmp_path / f"killed-at-{kill_at}"
        monkeypatch.setattr(files, "stage_file", dying)
        with pytest.raises(Killed):
            pki.init(folder, ["r0", "r1"])
        assert not list(folder.rglob(".*.tmp")), kill_at  # no stray copy of a key where a write stopped
        monkeypatch.setattr(files, "stage_file", real_stage)
        pki.init(folder, ["r0", "r1"])
        assert pki.identities(folder) == names, kill_at
        for name in names:
            assert Identity.load(folder / name).name == name, (kill_at, name)


def test_a_certificates_name_is_read_as_cryptography_reads_it(tmp_path):
    """The agent reads its certificate's common name from the DER with the standard library;
    for every identity of a PKI (a 64-character name too) it is cryptography's reading."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    pki.init(tmp_path / "p", ["r0", "r" * 58])
    certs = [f for f in (tmp_path / "p").rglob("*.pem") if f.name in ("cert.pem", "ca.pem")]
    assert len(certs) >= 10
    for f in certs:
        cert = x509.load_pem_x509_certificate(f.read_bytes())
        assert pki.common_name(f) == cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
    bad = tmp_path / "bad.pem"
    for text in ("not a certificate", "-----BEGIN CERTIFICATE-----\nMIIB\n-----END CERTIFICATE-----\n"):
        bad.write_text(text)
        with pytest.raises(UserError, match="not a certificate lcv can read"):
            pki.common_name(bad)


def test_a_pose_stream_that_stops_zeroes_the_robot_within_stale_s(tmp_path):
    """A real agent process, a test world that streams its poses and then stops: the agent's first
    zero command follows its last pose by no more than stale_s (and a few ms)."""
    import os
    import signal
    import subprocess
    import sys

    from lcv.keys import Keys
    from lcv.transport import free_endpoint

    stale = 0.3
    endpoint = free_endpoint()
    k = Keys("wd")
    with Bus(ZenohOptions(mode="router", listen=(endpoint,))) as world:
        alive: list[str] = []
        world.watch_alive(k.all_alive("robot"), lambda key, up: alive.append(key) if up else None)
        got: list[tuple[float, wire.Command]] = []
        world.subscribe(k.cmd_vel("r0"), lambda key, p: got.append((time.monotonic(), wire.decode(p, key))))
        log = open(tmp_path / "agent.log", "wb")
        agent = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "lcv.agent",
                "--swarm",
                "wd",
                "--id",
                "r0",
                "--task",
                "antipodal",
                "--connect",
                endpoint,
                "--insecure",
                "--stale",
                str(stale),
                "-v",
            ],
            stdout=log,
            stderr=log,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )
        try:
            deadline = time.monotonic() + 30
            while not alive and time.monotonic() < deadline:
                time.sleep(0.05)
            assert alive, (tmp_path / "agent.log").read_text()
            ep = wire.Episode(
                episode="wd1",
                task=TASK.id,
                order="realtime",
                steps=-1,
                ids=("r0", "r1", "r2", "r3"),
                controller=None,
                version=0,
                realtime=True,
                rate_hz=10.0,
                scenario=TASK.scenario.to_json(),
            )
            world.put(k.episode, wire.encode(ep))
            for tick in range(20):  # 2 s of poses at 10 Hz
                world.put(
                    k.world_pose("r0"),
                    wire.encode(wire.Pose(id="r0", stamp=float(tick), pos=(-10.0, 0.0), vel=(0.0, 0.0), group=0)),
                    reliable=False,
                )
                last_pose = time.monotonic()
                time.sleep(0.1)
            time.sleep(1.0)
        finally:
            os.killpg(agent.pid, signal.SIGTERM)
            agent.wait(timeout=10)
            log.close()
    moving = [c for t, c in got if t < last_pose and c.vel != (0.0, 0.0)]
    assert len(moving) >= 10  # it drove while poses came
    zero_at = next(t for t, c in got if t > last_pose and c.vel == (0.0, 0.0))
    delay = zero_at - last_pose
    assert delay <= stale + 0.05, f"first zero {delay:.3f} s after the last pose (stale_s {stale})"
    assert "own pose is stale" in (tmp_path / "agent.log").read_text()
