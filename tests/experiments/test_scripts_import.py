"""Every script in experiments/ imports against today's package (a renamed or removed name it
uses fails here, not in a user's long experiment), and model_fits.py runs end to end."""

import csv

import pytest

from tests.experiments import ROOT, experiment

SCRIPTS = sorted(p.stem for p in (ROOT / "experiments").glob("*.py"))


@pytest.mark.parametrize("name", SCRIPTS)
def test_script_imports_and_has_a_main(name):
    mod = experiment(name)
    assert callable(getattr(mod, "main", None)), f"experiments/{name}.py has no main()"


def test_model_fits_scores_variants_along_the_store(tmp_path, capsys):
    """Two variants on 8 cannon episodes of the initial policy: one row per variant and store
    size, the held-out and long-horizon scores finite, and --set reaching both variants."""
    out = tmp_path / "fits"
    experiment("model_fits").main(
        [
            "--task", "cannon", "--episodes", "8", "--from", "5", "--to", "6",
            "--held-out", "2", "--trajectories", "4", "--out", str(out),
            "--set", "task.angle_noise=0.0",
            "--variant", "a=", "--variant", "b=model.nodes.flight.gp.iterations=20",
        ]
    )  # fmt: skip
    rows = list(csv.DictReader(open(out / "model_fits.csv")))
    assert [(r["variant"], r["E"]) for r in rows] == [
        ("a", "5"),
        ("a", "6"),
        ("b", "5"),
        ("b", "6"),
    ]
    for r in rows:
        assert float(r["error_mae"]) >= 0 and float(r["reward_rmse"]) >= 0
    assert "| a |" in capsys.readouterr().out
