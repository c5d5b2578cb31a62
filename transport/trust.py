"""Who may do what on a swarm's wire: the router's access-control rules, generated from the
roles, and the per-user registry through which the tools on this machine find a running swarm.

Least privilege, default deny. The router (the world) checks what each client *sends* (ingress)
against its certificate's common name; everyone may receive what is published in the swarm
(reading is not acting; the observer role is exactly that and no more):

| identity        | may put                                        | may query                     |
| --------------- | ---------------------------------------------- | ----------------------------- |
| ``robot-<id>``  | its pose, ``cmd_vel``, ``ready`` and ``ack``   | the states: ``params/state``, |
|                 | under ``robot/<id>/``, its liveliness token,   | ``estop/state``, robots',     |
|                 | replies on its state; never parameters         | ``world/state``               |
| ``operator``    | ``params``, ``robot/*/params``, ``estop``      | the states, ``world/run``     |
| ``tuner``       | nothing                                        | the states, ``world/run``     |
| ``observer``    | nothing                                        | the states                    |

The world is the router itself; its own session is not a client of these rules. Clients connect
in client mode with multicast scouting and gossip off (with gossip, peers would reach each other
around the router's rules).
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import shutil
import uuid
from pathlib import Path

from lcv.errors import UserError
from lcv.files import write_text_atomic
from lcv.keys import NAME_RE, Keys

from .pki import robot_identity

log = logging.getLogger("lcv.transport")
READ = ["put", "delete", "reply", "query", "liveliness_token", "declare_subscriber", "declare_queryable"]


def acl(swarm: str, robots: tuple[str, ...] | list[str]) -> dict:
    """The router's ``access_control`` config for a swarm and its robots."""
    k = Keys(swarm)
    P = k.prefix
    rules: list[dict] = [
        # everyone may subscribe, and receive what is published, replied or declared in the swarm
        {
            "id": "read",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
            "key_exprs": [f"{P}/**"],
        },
        {"id": "receive", "permission": "allow", "flows": ["egress"], "messages": READ, "key_exprs": [f"{P}/**"]},
        {
            "id": "ask-state",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["query"],
            "key_exprs": [k.params_state, k.estop_state, k.all_states(), k.world_state],
        },
        {
            "id": "operator-act",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["put", "query"],
            "key_exprs": [k.params, f"{P}/robot/*/params", k.estop, k.run],
        },
        {"id": "tuner-run", "permission": "allow", "flows": ["ingress"], "messages": ["query"], "key_exprs": [k.run]},
    ]
    subjects = [{"id": name, "cert_common_names": [name]} for name in ("operator", "tuner", "observer")]
    policies = [
        {"rules": ["read", "receive", "ask-state", "operator-act"], "subjects": ["operator"]},
        {"rules": ["read", "receive", "ask-state", "tuner-run"], "subjects": ["tuner"]},
        {"rules": ["read", "receive", "ask-state"], "subjects": ["observer"]},
    ]
    for rid in robots:
        name = robot_identity(rid)
        rules.append(
            {
                "id": f"{name}-act",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["put"],
                "key_exprs": [k.robot_poses(rid), k.cmd_vel(rid), k.ready(rid), k.ack(rid)],
            }
        )
        rules.append(
            {
                "id": f"{name}-answer",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["declare_queryable", "reply"],
                "key_exprs": [k.state(rid)],
            }
        )
        rules.append(
            {
                "id": f"{name}-alive",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["liveliness_token"],
                "key_exprs": [f"{P}/alive/robot/{rid}/**"],
            }
        )
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append(
            {
                "rules": ["read", "receive", "ask-state", f"{name}-act", f"{name}-answer", f"{name}-alive"],
                "subjects": [name],
            }
        )
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# --- the registry of swarms running on this machine -----------------------------------------------
def state_dir() -> Path:
    """The per-user folder of running swarms ($XDG_STATE_HOME/lcv or ~/.local/state/lcv), 0700."""
    base = Path(os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state") / "lcv" / "swarms"
    base.mkdir(parents=True, exist_ok=True)
    os.chmod(base, 0o700)
    return base


def swarm_dir(swarm: str) -> Path:
    return state_dir() / Keys(swarm).swarm


def already_running(swarm: str, by: str) -> UserError:
    """The error for a second swarm of a name on one machine; ``by``: what runs the first."""
    return UserError(
        f"swarm {swarm!r} is already running on this machine ({by}); stop it first (lcv status "
        f"--swarm {swarm} shows it), or pick another name with --swarm"
    )


def claim_swarm(swarm: str) -> int:
    """Hold ``swarm``'s name on this machine for as long as the returned descriptor stays open (an
    exclusive lock on its state folder; the kernel lets go when the holder dies, however it dies).
    What the folder holds then is a dead launcher's leftovers (throwaway keys, a stale registry
    entry, perhaps half removed), so it is emptied. UserError if another launcher holds the name,
    or a live process without one advertises it."""
    sweep_leftovers()
    for _ in range(3):
        d = swarm_dir(swarm)
        d.mkdir(mode=0o700, exist_ok=True)
        try:
            fd = os.open(d, os.O_RDONLY | os.O_DIRECTORY)
        except FileNotFoundError:  # swept away between the two calls
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise already_running(swarm, "another launcher holds its name") from None
        except OSError as e:  # a file system without locks (some NFS homes): run, unguarded
            log.warning("cannot lock %s (%s): a second launch of swarm %r would not be refused", d, e, swarm)
        try:
            same = os.stat(d).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:  # not a folder its last holder removed while we waited to open it
            entry = find_swarm(swarm)
            if entry is not None:  # a world started by hand (lcv world), or a replay: no launcher
                os.close(fd)
                raise already_running(swarm, f"pid {entry['pid']} serves it")
            os.chmod(d, 0o700)
            for leftover in d.iterdir():
                if leftover.is_dir() and not leftover.is_symlink():
                    shutil.rmtree(leftover)
                else:
                    leftover.unlink()
            return fd
        os.close(fd)
    raise UserError(
        f"swarm {swarm!r}: its state folder {swarm_dir(swarm)} keeps changing; is another launcher "
        "starting and stopping it?"
    )


ESTOP_LATCH = "estop.json"  # in a swarm's state folder: its e-stop, kept between launches


def name_held(swarm: str) -> bool:
    """Whether a launcher on this machine holds ``swarm``'s name now (``claim_swarm``), without
    taking it: a shared lock that cannot be had means an exclusive one is held."""
    try:
        fd = os.open(swarm_dir(swarm), os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        os.close(fd)  # and with it the shared lock, if it was had


def latched_estop(swarm: str) -> str | None:
    """The reason of the e-stop kept engaged for ``swarm`` in its state folder, or None."""
    try:
        entry = json.loads((swarm_dir(swarm) / ESTOP_LATCH).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(entry, dict) or entry.get("engaged") is not True:
        return None
    return str(entry.get("reason", "engaged"))[:200]


def keep_estop(swarm: str, engaged: bool, reason: str) -> None:
    """Keep ``swarm``'s e-stop in its state folder, for as long as the folder lasts (the holder of
    its name: a launch, or a lab tune across its launches): engaged writes it, a release removes
    it. Nothing when the folder is not there (a world that does not advertise on this machine)."""
    d = state_dir() / Keys(swarm).swarm
    if not d.is_dir():
        return
    if engaged:
        write_text_atomic(d / ESTOP_LATCH, json.dumps({"engaged": True, "reason": reason}))
    else:
        (d / ESTOP_LATCH).unlink(missing_ok=True)


def release_swarm(swarm: str, claim: int) -> None:
    """Remove a claimed swarm's state folder (its registry entry, throwaway keys), then let go of
    its name (``_remove``: a launcher killed while removing it leaves no half of it)."""
    try:
        _remove(swarm_dir(swarm))
    except FileNotFoundError:
        pass
    except OSError as e:  # the run is over whatever happens here: say so, stop as planned
        log.warning("could not remove swarm %r's state folder %s: %s", swarm, swarm_dir(swarm), e)
    finally:
        os.close(claim)


def _remove(folder: Path) -> None:
    """Rename ``folder`` aside at once (``.removed-<uuid>``), then remove it: a kill meanwhile
    leaves nothing under its name, and ``sweep_leftovers`` finishes the job."""
    aside = state_dir() / f".removed-{uuid.uuid4().hex}"
    os.rename(folder, aside)
    shutil.rmtree(aside, ignore_errors=True)


def sweep_leftovers() -> None:
    """Remove what killed launchers and worlds left in the state folder: throwaway keys and
    registry entries of swarms nobody holds or serves, and folders renamed aside but not yet
    removed (a folder with neither is left alone: it may be one being made)."""
    for d in state_dir().iterdir():
        if d.name.startswith(".removed-"):
            shutil.rmtree(d, ignore_errors=True)
        elif NAME_RE.match(d.name) and ((d / "pki").is_dir() or (d / "swarm.json").is_file()):
            try:
                fd = os.open(d, os.O_RDONLY | os.O_DIRECTORY)
            except OSError:
                continue  # removed meanwhile
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                if find_swarm(d.name) is None:
                    _remove(d)
            except OSError:  # held by a live launcher (BlockingIOError), or removed meanwhile
                pass
            finally:
                os.close(fd)


def register_swarm(swarm: str, endpoint: str, pki: Path | None, pid: int) -> Path:
    """Advertise a swarm to the tools on this machine (``swarm.json`` in its state folder).
    UserError if another live process already advertises one of that name."""
    other = find_swarm(swarm)
    if other is not None and other.get("pid") != pid:
        raise already_running(swarm, f"pid {other['pid']} serves it")
    d = swarm_dir(swarm)
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    f = d / "swarm.json"
    entry = {
        "swarm": swarm,
        "endpoint": endpoint,
        "pki": None if pki is None else str(pki),
        "pid": pid,
        "started": process_started(pid),
    }
    write_text_atomic(f, json.dumps(entry))
    return f


def process_started(pid: int) -> str | None:
    """When process ``pid`` started (clock ticks since boot, /proc/<pid>/stat), or None if it is
    gone or a zombie: with the pid, it names one process, never a later one given the same pid."""
    try:
        stat = Path(f"/proc/{int(pid)}/stat").read_text()
    except (OSError, ValueError):
        return None
    fields = stat[stat.rfind(")") + 2 :].split()  # after "pid (comm) ": state is field 3, starttime 22
    return None if not fields or fields[0] in ("Z", "X") else fields[19]


def unregister_swarm(entry: Path) -> None:
    """Take back ``register_swarm``'s entry; its folder too when nothing else is in it (a
    launcher's folder still holds its keys: the launcher removes it)."""
    entry.unlink(missing_ok=True)
    try:
        entry.parent.rmdir()
    except OSError:
        pass  # not empty, or gone


def find_swarm(swarm: str) -> dict | None:
    """A running swarm's registry entry ({swarm, endpoint, pki, pid}), or None (none, or the
    process that registered it, its world or a replay, is gone)."""
    f = swarm_dir(swarm) / "swarm.json"
    try:
        entry = json.loads(f.read_text())
    except (OSError, ValueError):
        return None
    try:
        started = process_started(int(entry["pid"]))
    except (KeyError, ValueError, TypeError):
        return None
    if started is None or started != entry.get("started", started):
        return None  # a stale entry: its world died (or a later process has its pid)
    return entry


def running_swarms() -> list[str]:
    """Names of the swarms whose launchers are alive on this machine."""
    return sorted(
        d.name for d in state_dir().iterdir() if d.is_dir() and NAME_RE.match(d.name) and find_swarm(d.name) is not None
    )
