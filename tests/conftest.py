"""Session-wide fixtures."""

import pytest

from world.batch import shutdown_workers


@pytest.fixture(scope="session", autouse=True)
def _stop_batch_workers():
    """The batch engine's worker processes are started on first use; stop them at the end."""
    yield
    shutdown_workers()
