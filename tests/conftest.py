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


@pytest.fixture(autouse=True)
def _share_the_machine(request, tmp_path_factory):
    """A test marked ``alone`` (it asserts a latency of real processes) runs with no other test of
    this run beside it: it holds ``machine.lock`` exclusively, which every other test holds
    shared, in the folder the run's workers share. ``gate.lock`` keeps the others from taking the
    machine again while an ``alone`` test waits for it."""
    import fcntl

    base = tmp_path_factory.getbasetemp()
    folder = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    alone = request.node.get_closest_marker("alone") is not None
    with open(folder / "gate.lock", "a") as gate, open(folder / "machine.lock", "a") as machine:
        fcntl.flock(gate, fcntl.LOCK_EX)
        fcntl.flock(machine, fcntl.LOCK_EX if alone else fcntl.LOCK_SH)
        if not alone:
            fcntl.flock(gate, fcntl.LOCK_UN)
        try:
            yield
        finally:
            fcntl.flock(machine, fcntl.LOCK_UN)
            fcntl.flock(gate, fcntl.LOCK_UN)
