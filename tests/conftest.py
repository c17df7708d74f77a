"""The test session draws figures off-screen (matplotlib's Agg backend), as gpreps-train does,
whatever display the machine has; ``MPLBACKEND`` set by the caller wins."""

import os
import warnings

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def short_pendulum_contract():
    """``check_task(PendulumTask(duration=0.5), samples=8)`` run once for the session: its
    report and the warnings it gave (tests/tasks/test_pendulum.py checks that the contract
    holds, tests/testing/test_planted_bugs.py what it says it could not decide)."""
    from gpreps.tasks.pendulum import PendulumTask
    from gpreps.testing import check_task

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        report = check_task(PendulumTask(duration=0.5), samples=8)
    return report, list(caught)


@pytest.fixture(autouse=True, scope="session")
def _no_fsync_in_this_process():
    """``os.fsync`` checks its file descriptor but does not wait for the disk in the test
    process: what a power cut would lose cannot be tested here, and the episode store's fsyncs
    (two per file written) were seconds of the suite. The atomic rename, the temporary files
    and the kill tests (other processes, which fsync) are tested as they are."""
    real = os.fsync
    os.fsync = os.fstat
    try:
        yield
    finally:
        os.fsync = real
