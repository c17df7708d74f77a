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


def test_value_features_replays_updates_under_each_value_function(tmp_path, capsys):
    """A 4-episode cannon run; one replayed update per kind on its fixed model: a line each,
    the region's weight a fraction, and the run directory untouched."""
    from tests.helpers import train_in_process

    d = tmp_path / "run"
    out = train_in_process(
        None,
        "task=cannon", "algorithm=gpreps", "trainer.progress=false", "logger=none",
        "algorithm.initial_episodes=3", "algorithm.source.num_samples=40",
        "algorithm.source.num_trajectories=2", "trainer.max_episodes=4", f"hydra.run.dir={d}",
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    before = sorted((p.name, p.stat().st_mtime_ns) for p in d.rglob("*"))
    experiment("value_features").main(
        [str(d), "--updates", "1", "--features", "linear", "rbf", "per_context",
         "--per-context", "4", "--region", "0,0"]
    )  # fmt: skip
    text = capsys.readouterr().out
    for kind in ("linear", "rbf", "per_context (4 omegas per context)"):
        assert f"features={kind}" in text
    lines = [x for x in text.splitlines() if "update 1:" in x]
    assert len(lines) == 3
    assert all("region weight 1.000 of share 1.000" in x for x in lines)  # s >= (0, 0): all
    assert sorted((p.name, p.stat().st_mtime_ns) for p in d.rglob("*")) == before
