"""experiments/table2_pendulum.py on a hand-made sweep: first experience at each reward limit."""

import csv
import math
from pathlib import Path

from tests.experiments import experiment

table2 = experiment("table2_pendulum")


def job(sweep: Path, algorithm: str, seed: int, curve: list[tuple[float, float | str]]) -> None:
    d = sweep / f"seed={seed},{algorithm}"
    (d / ".hydra").mkdir(parents=True)
    choices = f"hydra:\n  runtime:\n    choices:\n      algorithm: {algorithm}\n"
    (d / ".hydra" / "hydra.yaml").write_text(choices)
    with open(d / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["experience_s", "eval_reward"])
        w.writeheader()
        w.writerows({"experience_s": s, "eval_reward": r} for s, r in curve)


def test_first_experience_at_each_limit_median_and_range(tmp_path, capsys):
    sweep = tmp_path / "sweep"
    job(sweep, "gpreps", 0, [(0, -500), (6, -200), (9, -50), (12, ""), (15, -5), (30, -1.0)])
    job(sweep, "gpreps", 1, [(0, -500), (6, -90), (20, -8), (40, -2)])
    job(sweep, "pilco", 0, [(0, -500), (6, -300)])
    job(sweep, "reps", 0, [(0, -500), (6, -300)])
    job(sweep, "pilco", 1, [(0, -500), (6, -1.2), (7, -40), (8, -1.4), (9, -1.6), (10, -0.9)])
    table2.main([str(sweep)])
    rows = {r["algorithm"]: r for r in csv.DictReader(open(sweep / "table2_pendulum.csv"))}
    g = rows["gpreps"]
    assert float(g["-100_median_s"]) == 7.5 and float(g["-100_min_s"]) == 6  # 9 and 6 s
    assert float(g["-10_median_s"]) == 17.5  # 15 and 20 s (the empty row is not evaluated)
    assert float(g["-1.5_median_s"]) == 30 and g["-1.5_reached"] == "1"
    p = rows["pilco"]
    assert float(p["-100_median_s"]) == 6 and p["-100_reached"] == "1"  # seed 1 only
    # seed 1 balances at 6 s, then -40 and -1.6 fall below -1.5 again: 2 of its 4 evaluations
    assert (p["relapses"], p["after_balance"]) == ("2", "4")
    assert (g["relapses"], g["after_balance"]) == ("0", "0")  # seed 0 balances at its last
    out = capsys.readouterr().out
    assert "| 2 of 4 |" in out and "(38.5)" in out
    assert math.isnan(float(rows["reps"]["-100_median_s"])) and rows["reps"]["-100_reached"] == "0"
    assert "not in 6 s, 0/1 (1425)" in out
    assert (sweep / "table2_pendulum.png").stat().st_size > 1000
