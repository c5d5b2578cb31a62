"""``python -m lcv.deploy.supervise``: keep one agent running on a robot computer (standard library
only: it runs in the robot's trimmed install).

    python -m lcv.deploy.supervise --state S.json --log A.log [--daemon] -- PYTHON -m lcv.agent ...

Starts the command, restarts it when it fails (exit code not 0, or killed) after a backoff of
1, 2, 4, ... 30 s (back to 1 s once it has run for 60 s), and stops it on SIGTERM: the agent gets
SIGTERM (its driver sends zero first) and, if it is still there after 10 s, SIGKILL. The state
file (JSON, rewritten atomically) says the supervisor's and the agent's pids, how often it was
started, its last exit and when; ``lcv deploy status`` reads it. ``--daemon`` detaches from the
SSH session that started it.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from typing import Any

BACKOFF_S = (1.0, 2.0, 4.0, 8.0, 16.0, 30.0)
LOG_ROTATE_BYTES = 20 * 2**20  # at a (re)start, a log this big becomes LOG.1 (the one before is dropped)
HEALTHY_S = 60.0
STOP_GRACE_S = 10.0


def write_state(path: str, state: dict) -> None:
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        json.dump(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def rotate(log_path: str) -> None:
    """Keep a robot's disk from filling with one endless log."""
    try:
        if os.path.getsize(log_path) >= LOG_ROTATE_BYTES:
            os.replace(log_path, log_path + ".1")
    except OSError:
        pass


def wait_for(child: subprocess.Popen, stopping) -> int:
    """The child's exit code; once ``stopping()`` (SIGTERM already sent), SIGKILL after the grace."""
    while True:
        try:
            return child.wait(timeout=0.5)
        except subprocess.TimeoutExpired:
            if stopping():
                try:
                    return child.wait(timeout=STOP_GRACE_S)
                except subprocess.TimeoutExpired:
                    os.killpg(child.pid, signal.SIGKILL)


def supervise(cmd: list[str], state_path: str, log_path: str) -> int:
    stopping = False
    child: subprocess.Popen | None = None

    def on_term(signum, frame):
        nonlocal stopping
        stopping = True
        if child is not None and child.poll() is None:
            child.send_signal(signal.SIGTERM)

    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    state: dict[str, Any] = {
        "supervisor": os.getpid(),
        "agent": None,
        "starts": 0,
        "last_exit": None,
        "started_at": None,
        "cmd": cmd,
        "stopping": False,
    }
    failures = 0
    while not stopping:
        rotate(log_path)
        with open(log_path, "ab") as log:
            log.write(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')} supervisor: starting the agent\n".encode())
            log.flush()
            child = subprocess.Popen(
                cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True
            )
        if stopping:  # SIGTERM came while it was being started
            child.send_signal(signal.SIGTERM)
        started = time.monotonic()
        state.update(agent=child.pid, starts=state["starts"] + 1, started_at=time.time())
        write_state(state_path, state)
        code = wait_for(child, lambda: stopping)
        state.update(agent=None, last_exit=code, exited_at=time.time())
        write_state(state_path, state)
        if stopping or code == 0:
            break
        failures = 1 if time.monotonic() - started > HEALTHY_S else failures + 1  # in a row
        delay = BACKOFF_S[min(failures - 1, len(BACKOFF_S) - 1)]
        with open(log_path, "ab") as log:
            log.write(f"--- supervisor: the agent exited with {code}; restarting in {delay:g} s\n".encode())
        deadline = time.monotonic() + delay
        while not stopping and time.monotonic() < deadline:
            time.sleep(0.1)
    state.update(stopping=True, supervisor=None)
    write_state(state_path, state)
    return 0


def daemonize() -> None:
    """Detach: the SSH session that started us may close."""
    if os.fork():
        os._exit(0)
    os.setsid()
    if os.fork():
        os._exit(0)
    devnull = os.open(os.devnull, os.O_RDWR)
    for fd in (0, 1, 2):
        os.dup2(devnull, fd)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m lcv.deploy.supervise", description=__doc__.split("\n\n")[0])
    p.add_argument("--state", required=True, help="the state file (JSON)")
    p.add_argument("--log", required=True, help="the agent's log (appended)")
    p.add_argument("--daemon", action="store_true", help="detach from the terminal / SSH session")
    p.add_argument("cmd", nargs=argparse.REMAINDER, help="-- the command to keep running")
    args = p.parse_args(argv)
    cmd = args.cmd[1:] if args.cmd[:1] == ["--"] else args.cmd
    if not cmd:
        p.error("give the command after --")
    if args.daemon:
        daemonize()
    return supervise(cmd, args.state, args.log)


if __name__ == "__main__":
    sys.exit(main())
