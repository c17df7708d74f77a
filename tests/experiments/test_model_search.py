"""experiments/model_search.py: the cross-entropy method on omega through a run's learned models."""

import pytest

from tests.experiments import experiment, snapshot, stopped_run


def test_model_search_finds_a_better_throw_than_the_initial_policy(tmp_path, capsys):
    """A cannon run stopped after its 12 random-exploration shots still has the initial policy
    (it lands about 3.4 m away); searched through the models fitted on those shots, targets
    within the shots' spread get omegas that the models predict and the simulator confirms to be
    better (beyond it, at 8 m, what the models extrapolate varies with the draws);
    nothing in the run directory is written."""
    run = stopped_run(
        tmp_path / "run",
        [
            "task=cannon",
            "algorithm=gpreps",
            "trainer.max_episodes=12",
            "algorithm.initial_episodes=12",
            "task.angle_noise=0.0",
            "task.speed_noise=0.0",
        ],
    )
    before = snapshot(run)
    rows = experiment("model_search").main(
        [str(run), "--contexts", "4.0,1.0", "6.0,1.0", "--population", "200", "--elites", "20"]
    )
    assert [r["context"] for r in rows] == [[4.0, 1.0], [6.0, 1.0]]
    for r in rows:
        assert r["policy_real"] > 0.25  # the initial policy misses both (noise-free, no model)
        assert r["search_pred"] < 0.6 * r["policy_pred"]  # the models predict a better throw
        assert r["search_real"] < 0.75 * r["policy_real"]  # and it is better in the simulator
        assert r["moved"] > 0.5
    assert "context 4, 1: policy mean error" in capsys.readouterr().out
    assert snapshot(run) == before
    with pytest.raises(SystemExit, match="elites"):
        experiment("model_search").main([str(run), "--contexts", "7.0,1.0", "--elites", "0"])
