"""experiments/throwing_tracking.py: reference and throw excess, saturated steps per target."""

import csv

import pytest
import torch

from gpreps.tasks.throwing import ThrowingTask
from tests.experiments import experiment, snapshot, stopped_run


def test_tracking_counts_saturation_against_the_torque_limits(tmp_path, capsys):
    """The far targets by default (x >= far_region's 13 m: the grid's five at 15 m), all 25
    with --all; the demonstration's reference stays inside the joint limits. With torque
    limits no controller reaches (1e6 N m) no step saturates and the throw follows the
    reference inside the limits; with 1 N m (nearly) every step saturates on every joint, the chain
    falls and leaves the limits though its reference does not; nothing in the run is written."""
    # stopped after two random-exploration throws: the initial policy
    run = stopped_run(
        tmp_path / "run",
        [
            "task=throwing",
            "algorithm=gpreps",
            "trainer.max_episodes=2",
            "algorithm.initial_episodes=2",
        ],
    )
    before = snapshot(run)
    script = experiment("throwing_tracking")
    far = script.main([str(run)])
    assert [r["target"][0] for r in far] == [15.0] * 5
    assert len(script.main([str(run), "--all"])) == 25
    free = script.main([str(run), "--all", "--set", "task.torque_limit=[1e6,1e6,1e6,1e6]"])
    weak = script.main([str(run), "--all", "--set", "task.torque_limit=[1.0,1.0,1.0,1.0]"])
    for r in free:
        assert r["saturated"] == [0, 0, 0, 0]
        assert r["reference_excess"] == 0.0 and r["excess"] < 0.05
    for r in weak:
        assert min(r["saturated"]) >= 95  # of 100 (2 s at 50 Hz); a command crossing zero may not
        assert r["reference_excess"] == 0.0 and r["excess"] > 1.0
    assert "saturated steps per joint" in capsys.readouterr().out
    assert snapshot(run) == before


def test_tracking_reads_the_omegas_of_an_eval_file(tmp_path):
    """--omegas takes the targets and omegas of a gpreps-eval file (the task from
    --experiment): the initial omega thrown at two targets gives the same throw twice
    (the same saturated steps and excess; errors that differ by the targets' distance at most);
    a RUN_DIR together with --omegas, or --omegas without --experiment, is refused."""
    omega = ThrowingTask().initial_omega().tolist()
    path = tmp_path / "eval.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["target_x", "target_y", *(f"omega_{i}" for i in range(len(omega)))])
        w.writerow([15.0, 4.0, *omega])
        w.writerow([5.0, 0.0, *omega])
    script = experiment("throwing_tracking")
    args = ["--omegas", str(path), "--experiment", "throwing_more_pseudo_inputs"]
    far, near = script.main([*args, "--all"])
    assert far["target"] == [15.0, 4.0] and near["target"] == [5.0, 0.0]
    assert far["saturated"] == near["saturated"]
    # one batch, two rows of the same arithmetic: equal up to round-off, whatever the kernels
    assert far["excess"] == pytest.approx(near["excess"], rel=1e-9, abs=1e-12)
    assert far["reference_excess"] == 0.0
    gap = float(torch.tensor([10.0, 4.0]).norm())
    assert abs(far["error"] - near["error"]) <= gap + 1e-9
    assert len(script.main(args)) == 1  # the far target alone
    with pytest.raises(SystemExit):
        script.main([str(tmp_path), *args])
    with pytest.raises(SystemExit):
        script.main(["--omegas", str(path)])
