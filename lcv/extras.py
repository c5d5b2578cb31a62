"""The optional parts of the install, by purpose, and the one check every command makes before
it does any work: a command whose extra is missing says the pip line and exits 2.

The core install (numpy, msgpack, eclipse-zenoh, cryptography) is what a robot computer and the
world process run. Each extra below names the modules it brings, as imported, so the check reads
only the installed packages' metadata (``importlib.util.find_spec``) and imports nothing.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Iterable

from .errors import UserError

#: extra -> (what it is for, the import names it provides). The same names as pyproject.toml's
#: [project.optional-dependencies] (tests/test_packaging.py holds the two together).
EXTRAS: dict[str, tuple[str, tuple[str, ...]]] = {
    "tune": ("tuning and experiments", ("skopt", "cma")),
    "viz": ("pictures and reports", ("matplotlib", "PIL")),
    "record": ("recordings, replay and the live view", ("mcap", "lz4", "foxglove")),
    # rclpy is not checked here: its wheels exist for x86_64 only, and a ROS install's rclpy on
    # another interpreter serves as well (the driver's child process says which is missing)
    "ros2": ("the ROS 2 drivers and pose sources", ("rosbags",)),
    "deploy": ("deploying to robot computers over SSH", ("asyncssh",)),
    "mocap": ("motion capture (Vicon, OptiTrack, Qualisys, VRPN ...)", ("motioncapture",)),
    "crazyflie": ("the Crazyflie driver", ("cflib",)),
    "cluster": ("episodes on a Dask cluster", ("distributed",)),
}


def missing(extra: str) -> list[str]:
    """The import names of ``extra`` that are not installed (empty: the extra is there)."""
    return [m for m in EXTRAS[extra][1] if importlib.util.find_spec(m) is None]


def pip_line(extras: Iterable[str]) -> str:
    """The command that installs these extras: ``pip install 'lcv-swarm[tune,viz]'``."""
    return f"pip install 'lcv-swarm[{','.join(sorted(set(extras)))}]'"


def require(*extras: str, what: str) -> None:
    """Raise a UserError (exit 2) naming the pip line when any of ``extras`` is not installed.

    what: the command or part that needs them, for the message ("lcv tune")."""
    unknown = [e for e in extras if e not in EXTRAS]
    if unknown:
        raise ValueError(f"no extra named {unknown}")  # a bug in the caller, not the user's input
    lacking = [e for e in dict.fromkeys(extras) if missing(e)]
    if lacking:
        uses = "; ".join(f"{e}: {EXTRAS[e][0]}" for e in lacking)
        raise UserError(f"{what} needs what the core install leaves out ({uses}): {pip_line(lacking)}")
