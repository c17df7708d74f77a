"""The shell entry points, run as a user would (subprocesses)."""

import csv
import subprocess
import sys

import pytest

from gpreps.cli import evaluate

TRAIN = [sys.executable, "-m", "gpreps.cli"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli") / "run"
    out = subprocess.run(
        [
            *TRAIN,
            "task=cannon",
            "algorithm=reps",
            "trainer.max_episodes=40",
            "trainer.progress=false",
            f"hydra.run.dir={d}",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    assert "gpreps: after 40 real episodes" in out.stdout
    assert "tensorboard --logdir" in out.stdout
    return d


def test_eval_writes_one_row_per_context(run_dir, tmp_path, capsys):
    contexts = tmp_path / "c.csv"
    contexts.write_text("distance,height\n4.0,0.5\n7.5,1.0\n")
    out = tmp_path / "out.csv"
    evaluate([str(run_dir), "--contexts", str(contexts), "--out", str(out)])
    rows = list(csv.DictReader(open(out)))
    assert [r["distance"] for r in rows] == ["4.0", "7.5"]
    assert {"reward", "error"} <= set(rows[0])
    assert all(float(r["error"]) >= 0 for r in rows)
    assert "2 contexts" in capsys.readouterr().out


def test_eval_rejects_wrong_columns(run_dir, tmp_path, capsys):
    contexts = tmp_path / "c.csv"
    contexts.write_text("x,y,z\n1,2,3\n")
    with pytest.raises(SystemExit) as e:
        evaluate([str(run_dir), "--contexts", str(contexts), "--out", str(tmp_path / "o.csv")])
    assert e.value.code == 2
    assert "expected the task's context_names ['distance', 'height']" in capsys.readouterr().err


@pytest.mark.parametrize(
    "override,message",
    [
        ("algorithm=nosuch", "nosuch"),
        ("task=nosuch", "nosuch"),
        ("algorithm.learner.epsilon=0", "epsilon=0"),
        ("trainer.num_threads=0", "trainer.num_threads=0"),
        ("trainer.num_threads=two", "trainer.num_threads='two'"),
    ],
)
def test_bad_input_is_named_before_any_episode(tmp_path, override, message):
    d = tmp_path / "run"
    out = subprocess.run(
        [*TRAIN, override, f"hydra.run.dir={d}"], capture_output=True, text=True, timeout=300
    )
    assert out.returncode != 0
    assert message in out.stderr
    assert not list((d / "episodes").glob("*.pt")) if (d / "episodes").exists() else True
