"""Checks users reuse for their own tasks, nodes and policies (the checks ours get).

    from gpreps.testing import check_task
    def test_my_task(): check_task(MyTask())

or subclass :class:`TaskTestCase` (pytest collects it) and set ``make_task`` (and, for a
ModelBasedTask, ``make_graph``). ``check_task`` runs ``check_model`` on a ModelBasedTask (with
``graph=`` or :func:`default_graph`); ``check_node`` checks a forward-model node type. The rules
are in :mod:`gpreps.testing.checks`; both return a :class:`ContractReport` of what was checked
(what could not be decided is also a :class:`ContractNotChecked` warning).
"""

from gpreps.testing.checks import (
    ContractNotChecked,
    ContractReport,
    TaskTestCase,
    check_model,
    check_node,
    check_policy,
    check_task,
    default_graph,
)

__all__ = [
    "ContractNotChecked",
    "ContractReport",
    "TaskTestCase",
    "check_model",
    "check_node",
    "check_policy",
    "check_task",
    "default_graph",
]
