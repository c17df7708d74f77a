"""experiments/true_nodes.py: a GPREPS run with forward-model nodes replaced by the simulator."""

from tests.experiments import experiment


def test_true_nodes_run_scores_the_samples_by_the_simulator(tmp_path, capsys):
    """The cannon with its two nodes replaced (noise-free launch): no model error is logged
    as a learned node's would be, the run learns, and the printed line names the nodes."""
    mod = experiment("true_nodes")
    overrides = [
        "trainer.max_episodes=12",
        "algorithm.source.num_samples=60",
        "algorithm.source.num_trajectories=2",
        "trainer.progress=false",
        "task.angle_noise=0.0",
        "task.speed_noise=0.0",
    ]
    last = mod.main(
        ["--task", "cannon", "--replace", "release,flight", "--out", str(tmp_path / "r"), "--"]
        + overrides
    )
    assert last["episode"] == 12
    assert abs(last["model_reward_bias"]) < 1e-9  # the model is the (noise-free) simulator
    assert "true_nodes release,flight: eval_error" in capsys.readouterr().out
