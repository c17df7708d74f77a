"""Checks users reuse for their own tasks, nodes and policies (the checks ours get).

    from gpreps.testing import check_task
    def test_my_task(): check_task(MyTask())

or subclass :class:`TaskTestCase` (pytest collects it) and set ``make_task``.
"""

from gpreps.testing.checks import TaskTestCase, check_policy, check_task

__all__ = ["TaskTestCase", "check_policy", "check_task"]
