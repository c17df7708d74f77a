"""experiments/aggregate.py on a hand-made sweep: curves, values at episodes, no-fall thresholds."""

import csv
from pathlib import Path

import pytest

from tests.experiments import experiment

aggregate = experiment("aggregate")


def job(sweep: Path, seed: int, rows: list[dict]) -> None:
    d = sweep / f"algorithm=gpreps,seed={seed}"
    (d / ".hydra").mkdir(parents=True)
    (d / ".hydra" / "overrides.yaml").write_text(f"- algorithm=gpreps\n- seed={seed}\n")
    with open(d / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def row(ep, err, fell, wall):
    return {
        "episode": ep,
        "eval_reward": -err,
        "eval_error": err,
        "eval_fell_rate": fell,
        "update_s": 2.0,
        "wall_s": wall,
    }


def test_aggregate_values_thresholds_and_timing(tmp_path, capsys):
    sweep = tmp_path / "sweep"
    # seed 0 reaches 0.1 m at episode 20 but still falls there; no falls from episode 30
    job(sweep, 0, [row(0, 5.0, 1, 0), row(20, 0.1, 0.2, 60), row(30, 0.05, 0, 90)])
    # seed 1 never gets below 0.5 m; its run ends at episode 20
    job(sweep, 1, [row(0, 5.0, 1, 0), row(10, 1.0, 0, 30), row(20, 0.5, 0, 60)])
    oracle = tmp_path / "oracle.csv"
    oracle.write_text("target_x,target_y,error,fell,reward\n5,0,0.001,0,-0.1\n6,0,0.003,0,-0.3\n")
    aggregate.main(
        [
            str(sweep),
            "--name",
            "t",
            "--out",
            str(tmp_path),
            "--thresholds",
            "0.1",
            "--at",
            "20",
            "30",
            "--no-falls",
            "--best-achievable",
            str(oracle),
        ]
    )
    out = capsys.readouterr().out
    with open(tmp_path / "t.csv") as f:
        curve = {int(r["episode"]): r for r in csv.DictReader(f)}
    assert float(curve[20]["error_mean"]) == pytest.approx(0.3)  # (0.1 + 0.5) / 2
    assert int(curve[30]["seeds"]) == 1
    # @20 both seeds; @30 only seed 0 (seed 1 never got there: nan, not its last value)
    assert (
        "| -0.30 +- 0.20 | 0.300 +- 0.200 | 0.10 | -0.05 +- 0.00 | 0.050 +- 0.000 | 0.00 |" in out
    )
    assert "0.1 m: 30 [30, 30] (1/2)" in out  # episode 20 does not count: it fell
    assert "2.00 s per update (6 updates)" in out
    assert (tmp_path / "t.png").stat().st_size > 0


def test_region_keys_covariance_labels_and_default_output_folder(tmp_path, capsys):
    sweep = tmp_path / "sweep"
    for seed, far in ((0, 0.5), (1, 0.05)):
        r = [row(0, 5.0, 0, 0), row(10, 0.1, 0, 30)]
        r[0]["eval_error_far"], r[1]["eval_error_far"] = 6.0, far
        job(sweep, seed, r)
    ml = tmp_path / "ml"
    job(ml, 0, [row(0, 5.0, 0, 0), row(10, 2.0, 0, 30)])
    overrides = ml / "algorithm=gpreps,seed=0" / ".hydra" / "overrides.yaml"
    overrides.write_text("- algorithm=gpreps\n- seed=0\n- algorithm.learner.covariance=ml\n")
    aggregate.main(
        [str(sweep), str(ml), "--name", "r", "--thresholds", "0.1", "--no-falls"]
        + ["--error-keys", "eval_error", "eval_error_far"]
    )
    out = capsys.readouterr().out
    assert (sweep / "r.csv").exists() and (sweep / "r.png").exists()  # the first sweep's folder
    assert "| gpreps[ml] | 1 |" in out
    far = out[out.index("until eval_error_far") :]
    assert "gpreps: 0.1 m: 10 [10, 10] (1/2); final 0.275 +- 0.225" in far
    assert "gpreps[ml]: 0.1 m: never (0/1); final nan +- nan" in far


def test_labels_tell_variants_of_one_algorithm_apart(tmp_path, capsys):
    old, new = tmp_path / "old", tmp_path / "new"
    job(old, 0, [row(0, 5.0, 0, 0), row(10, 1.0, 0, 30)])
    job(new, 0, [row(0, 5.0, 0, 0), row(10, 0.2, 0, 30)])
    aggregate.main(
        [str(old), str(new), "--name", "v", "--out", str(tmp_path), "--labels", "old", "new"]
    )
    out = capsys.readouterr().out
    assert "| gpreps[old] | 1 | 10 | -1.000 +- 0.000 | 1.000 +- 0.000 |" in out
    assert "| gpreps[new] | 1 | 10 | -0.200 +- 0.000 | 0.200 +- 0.000 |" in out
    with pytest.raises(SystemExit):
        aggregate.main([str(old), str(new), "--name", "v", "--labels", "one"])
