"""The end-to-end update benchmark runs, splits the update and compares variants."""

from __future__ import annotations

import pytest

from gpreps.bench.update import main
from gpreps.errors import ConfigError

SMALL = [
    "--set", "algorithm.source.num_samples=20",
    "--set", "algorithm.source.num_trajectories=2",
    "--set", "model.nodes.flight.gp.iterations=5",
    "--set", "model.nodes.release.gp.iterations=5",
]  # fmt: skip


def test_update_benchmark_times_the_split_of_one_update(capsys):
    out = main(
        [
            "--task",
            "cannon",
            "--episodes",
            "4,6",
            "--repeats",
            "1",
            *SMALL,
            "--compare",
            "model.nodes.flight.warm_start=true",
        ]  # fmt: skip
    )
    assert set(out["sizes"]) == {4, 6}
    for E in (4, 6):
        for variant in ("base", "compare"):
            row = out["sizes"][E][variant]
            for key in ("update_s", "draw_s", "fit_flight_s", "fit_release_s", "rollout_s",
                        "reward_s", "dual_s", "policy_fit_s"):  # fmt: skip
                assert row[key] > 0, key
            skip = ("update_s", "draw_s", "other_s")
            parts = sum(v for k, v in row.items() if k not in skip and not k.startswith("rollout."))
            assert parts + row["other_s"] == pytest.approx(row["update_s"])
            assert row["draw_s"] <= row["update_s"]
            # the rollout's split: each node's sampling and the task's work around it
            inner = row["rollout.release_s"] + row["rollout.flight_s"] + row["rollout.task_s"]
            assert inner == pytest.approx(row["rollout_s"])
            assert row["rollout.release_s"] > 0 and row["rollout.flight_s"] > 0
    text = capsys.readouterr().out
    assert "torch threads 1" in text and "base / compare update time" in text


@pytest.mark.parametrize("sizes", ["1", "a,b", ""])
def test_bad_store_sizes_are_named(sizes):
    with pytest.raises(ConfigError, match="--episodes"):
        main(["--task", "cannon", "--episodes", sizes])


def test_pilco_update_split_into_fit_and_the_optimisers_forward_and_backward(capsys):
    out = main(
        [
            "--task",
            "pendulum",
            "--algorithm",
            "pilco",
            "--episodes",
            "3",
            "--repeats",
            "1",
            "--set",
            "task.duration=0.5",
            "--set",
            "algorithm.initial_episodes=2",
            "--set",
            "algorithm.learner.iterations=2",
            "--set",
            "algorithm.source.max_points=20",
            "--set",
            "algorithm.source.iterations=3",
        ]  # fmt: skip
    )
    row = out["sizes"][3]["base"]
    for key in ("update_s", "draw_s", "fit_s", "cost_forward_s", "cost_backward_s"):
        assert row[key] > 0, key
    parts = row["fit_s"] + row["cost_forward_s"] + row["cost_backward_s"] + row["other_s"]
    assert parts == pytest.approx(row["update_s"])
    assert row["cost_evaluations"] >= 2 and row["cost_evaluations"] == int(row["cost_evaluations"])
    text = capsys.readouterr().out
    assert "algorithm pilco, GP points <= 20" in text and "cost_evaluations " in text
