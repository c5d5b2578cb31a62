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


def _is_alone(item) -> bool:
    return item.get_closest_marker("alone") is not None


def pytest_collection_modifyitems(items):
    """The ``alone`` tests first, in the order collected: the worker that gets them (xdist's
    worksteal hands each worker a contiguous share) runs them back to back, holding the machine
    from the first to the last, so it waits once for the other worker's test, not once each."""
    items.sort(key=lambda item: not _is_alone(item))


NEXT_IS_ALONE = pytest.StashKey[bool]()


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_protocol(item, nextitem):
    item.stash[NEXT_IS_ALONE] = nextitem is not None and _is_alone(nextitem)


#: the locks this worker holds while it runs ``alone`` tests in a row: (gate, machine) files
_held: list = []


@pytest.fixture(autouse=True)
def _share_the_machine(request, tmp_path_factory):
    """A test marked ``alone`` (it asserts a latency of real processes) runs with no other test of
    this run beside it: it holds ``machine.lock`` exclusively, which every other test holds
    shared, in the folder the run's workers share. ``gate.lock`` keeps the others from taking the
    machine again while an ``alone`` test waits for it. When the next test of this worker is
    ``alone`` too, the machine is kept for it."""
    import fcntl

    alone = _is_alone(request.node)
    if not _held:
        base = tmp_path_factory.getbasetemp()
        folder = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
        gate, machine = open(folder / "gate.lock", "a"), open(folder / "machine.lock", "a")
        fcntl.flock(gate, fcntl.LOCK_EX)
        fcntl.flock(machine, fcntl.LOCK_EX if alone else fcntl.LOCK_SH)
        if not alone:
            fcntl.flock(gate, fcntl.LOCK_UN)
        _held.extend((gate, machine))
    try:
        yield
    finally:
        if not (alone and request.node.stash.get(NEXT_IS_ALONE, False)):
            gate, machine = _held
            _held.clear()
            fcntl.flock(machine, fcntl.LOCK_UN)
            fcntl.flock(gate, fcntl.LOCK_UN)
            gate.close()
            machine.close()
