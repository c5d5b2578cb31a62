"""Session-wide fixtures."""

import os

import pytest

from lcv.world.batch import shutdown_workers


@pytest.fixture(scope="session", autouse=True)
def _own_state_folder(tmp_path_factory):
    """The suite's swarms register in a folder of its own (inherited by every process it starts),
    not in the user's ~/.local/state/lcv, where an earlier run's leftovers or a swarm the user is
    running would meet them."""
    old = os.environ.get("XDG_STATE_HOME")
    os.environ["XDG_STATE_HOME"] = str(tmp_path_factory.mktemp("state"))
    yield
    if old is None:
        del os.environ["XDG_STATE_HOME"]
    else:
        os.environ["XDG_STATE_HOME"] = old


@pytest.fixture(scope="session", autouse=True)
def _stop_batch_workers():
    """The batch engine's worker processes are started on first use; stop them at the end."""
    yield
    shutdown_workers()
