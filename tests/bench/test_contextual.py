"""The contextual-learner benchmark: problems with a known optimum, and a tiny run that prints."""

from __future__ import annotations

import json

import pytest
import torch

from gpreps.bench import contextual
from gpreps.bench.contextual import PROBLEMS, ContextualProblem, evaluation_contexts
from gpreps.errors import ConfigError

DT = torch.float64


@pytest.mark.parametrize("name", sorted(PROBLEMS))
def test_the_optimum_is_linear_in_the_context_with_value_zero(name):
    problem = ContextualProblem.make(name, 6, 2, seed=3)
    s = evaluation_contexts(2)
    best = problem.optimum(s)
    torch.testing.assert_close(problem(best, s), torch.zeros(len(s), dtype=DT), atol=1e-9, rtol=0)
    worse = problem(best + 0.1 * torch.randn(best.shape, dtype=DT), s)
    assert bool((worse < 0).all())


def test_known_values():
    x = torch.tensor([[1.0, 2.0]], dtype=DT)
    zero = torch.zeros(1, 0, dtype=DT)
    p = ContextualProblem("sphere", torch.zeros(2, 0, dtype=DT))
    assert float(p(x, zero)) == -5.0
    assert float(ContextualProblem("ellipsoid", p.G)(x, zero)) == pytest.approx(-(1 + 4e6))
    # Rosenbrock at x + 1 = (2, 3): 100 (3 - 4)^2 + (1 - 2)^2
    assert float(ContextualProblem("rosenbrock", p.G)(x, zero)) == pytest.approx(-101.0)
    # Rastrigin at integers: 20 + 1 + 4 - 10 (1 + 1)
    assert float(ContextualProblem("rastrigin", p.G)(x, zero)) == pytest.approx(-5.0)


def test_tiny_run_prints_json(capsys):
    argv = ["--dim", "3", "--context-dim", "1", "--samples", "10", "--evaluations", "60",
            "--at", "30", "60", "--seeds", "2", "--json",
            "--learners", "reps-ml", "reps-entropy", "ccmaes"]  # fmt: skip
    assert contextual.main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert [r["learner"] for r in out["rows"]] == ["reps-ml", "reps-entropy", "ccmaes"]
    for row in out["rows"]:
        assert set(row["median"]) == {"30", "60"}
        assert all(v < 0 for v in row["median"].values())


def test_unknown_learner_is_named():
    with pytest.raises(ConfigError, match="learner='cmaes'"):
        contextual.main(["--learners", "cmaes", "--evaluations", "10", "--samples", "5"])
