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
