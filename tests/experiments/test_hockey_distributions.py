"""experiments/hockey_distributions.py on hand-made hockey run directories."""

import csv
from pathlib import Path

import pytest

from tests.experiments import experiment

hd = experiment("hockey_distributions")

KEYS = ("eval", "eval_disc", "eval_journal")


def run(
    tmp_path: Path, name: str, shape: str, seed: int, evals: dict[int, tuple], floor: bool = True
) -> Path:
    """A run directory whose metrics.csv has an update row without evaluation between the
    evaluated ones (evals: episode -> (grid, disc, journal) errors; hit rates 1 - error; floor
    rates error / 2, or no floor columns)."""
    d = tmp_path / name
    (d / ".hydra").mkdir(parents=True)
    (d / ".hydra" / "config.yaml").write_text(f"seed: {seed}\ntask:\n  context_shape: {shape}\n")
    rows = []
    for ep, errors in evals.items():
        rows.append({"episode": ep - 1, **{f"{k}_error": "" for k in KEYS}})
        rows[-1].update({f"{k}_hit_rate": "" for k in KEYS})
        rows.append({"episode": ep})
        for k, e in zip(KEYS, errors):
            rows[-1].update({f"{k}_error": e, f"{k}_hit_rate": 1 - e})
            if floor:
                rows[-1][f"{k}_floor_rate"] = e / 2
    if floor:
        rows[0].update({f"{k}_floor_rate": "" for k in KEYS})
    with open(d / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[1]))
        w.writeheader()
        w.writerows(rows)
    return d


def test_rows_at_an_episode_groups_and_targets(tmp_path, capsys):
    a = run(tmp_path, "a", "disc", 1, {10: (0.3, 0.2, 0.25), 100: (0.09, 0.04, 0.06)})
    b = run(tmp_path, "b", "disc", 0, {10: (0.4, 0.3, 0.35), 100: (0.2, 0.06, 0.1)})
    c = run(tmp_path, "c", "box", 0, {100: (0.1, 0.01, 0.02), 120: (0.5, 0.5, 0.5)}, floor=False)
    rows = hd.main([str(a), str(b), str(c), "--episode", "100"])
    assert [(r["shape"], r["seed"], r["episode"]) for r in rows] == [
        ("box", 0, 100),
        ("disc", 0, 100),
        ("disc", 1, 100),
    ]
    assert rows[2]["eval_disc_error"] == pytest.approx(0.04)
    assert rows[2]["eval_disc_hit_rate"] == pytest.approx(0.96)
    out = capsys.readouterr().out
    assert (
        "| disc | 1 | 100 | 0.090 / 0.91 | 0.040 / 0.96 | 0.060 / 0.94 | 0.04 / 0.02 / 0.03 |"
        in out
    )
    assert "| box | 0 | 100 | 0.100 / 0.90 | 0.010 / 0.99 | 0.020 / 0.98 | - / - / - |" in out
    # the largest floor rate of the disc runs at episode 100: seed 0's 0.2 / 2 on the grid
    assert (
        "blade below the floor on at most 0.10 / 0.03 / 0.05 (grid / AAAI disc / journal box)"
        in out
    )
    assert "on at most - / - / -" in out  # the box run recorded no floor rate
    # disc: the disc errors 0.06 and 0.04 -> mean 0.05, std 0.014; only seed 1 meets the target
    assert "trained on disc, 2 runs: grid 0.145 +- 0.078 m" in out
    assert "AAAI disc 0.050 +- 0.014 m" in out and "disc target met 1/2" in out
    assert "trained on box, 1 runs" in out and "grid <= 0.10 m 1/1" in out
    assert hd.main([str(c)])[0]["episode"] == 120  # without --episode: the last evaluation


def test_a_run_without_an_evaluation_by_then_is_named(tmp_path):
    c = run(tmp_path, "c", "box", 0, {100: (0.1, 0.01, 0.02)})
    with pytest.raises(SystemExit, match="no evaluation in metrics.csv at or before episode 50"):
        hd.main([str(c), "--episode", "50"])
