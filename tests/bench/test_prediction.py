"""gpreps.bench.prediction on a small GP: every figure it prints is there and positive, the
arithmetic floor of the same GP's sizes among them."""

from __future__ import annotations

from gpreps.bench import prediction


def test_prediction_benchmark_gives_its_figures_and_the_floor():
    r = prediction.measure(points=30, trajectories=20, repeats=1)
    assert r["points"] == 30 and r["horizon"] == 60
    for key in ("moment_matching_s", "sampling_s", "per_trajectory_s", "floor_s"):
        assert r[key] > 0, key
    assert r["trajectories_per_moment_matching"] > 0
    text = prediction.report(r, 1)
    assert "their products with beta alone:" in text and "paper: 300" in text
