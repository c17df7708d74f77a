"""The test session draws figures off-screen (matplotlib's Agg backend), as gpreps-train does,
whatever display the machine has; ``MPLBACKEND`` set by the caller wins."""

import os
import warnings

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def short_pendulum_contract():
    """``check_task`` on the shipped pendulum (``conf/task/pendulum.yaml``) with 0.5 s episodes
    and 8 samples (``tests.helpers.SHORT_PENDULUM``), run once for the session: its report and the
    warnings it gave (tests/tasks/test_pendulum.py checks that the contract holds,
    tests/testing/test_planted_bugs.py that every shipped task keeps it and what it says it
    could not decide); under pytest-xdist once per worker that needs it."""
    from hydra.utils import instantiate

    from gpreps.testing import check_task
    from tests.helpers import SHORT_PENDULUM, compose_config

    name, overrides, kwargs = SHORT_PENDULUM
    task = instantiate(compose_config([f"task={name}", *overrides]).task)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        report = check_task(task, **kwargs)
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
