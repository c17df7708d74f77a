"""The shell entry points, run as a user would (subprocesses)."""

import csv
import subprocess
import sys

import pytest
from omegaconf import OmegaConf

import gpreps.cli as cli
from gpreps.cli import _build, evaluate
from gpreps.errors import ConfigError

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
    assert len(list((d / "episodes").glob("*.pt"))) == 40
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
        ("model=nosuch", "conf/model/nosuch.yaml is not on the config search path"),
    ],
)
def test_bad_input_is_named_before_any_episode(tmp_path, override, message):
    d = tmp_path / "run"
    out = subprocess.run(
        [*TRAIN, override, f"hydra.run.dir={d}"], capture_output=True, text=True, timeout=300
    )
    assert out.returncode != 0
    assert message in out.stderr
    assert "Traceback" not in out.stderr
    # named before the Trainer opened its episode store: nothing but Hydra's own files written
    # (a good run writes episodes/000000.pt ..., see the run_dir fixture)
    assert {p.name for p in d.glob("*")} <= {".hydra", "cli.log"}


def test_model_null_means_no_model(monkeypatch):
    """Hydra cannot set a group to null: gpreps-train reads ``model=null`` as ``~model``."""
    seen = []
    monkeypatch.setattr(cli, "train_job", lambda: seen.append(list(sys.argv[1:])))
    monkeypatch.setattr(sys, "argv", ["gpreps-train", "algorithm=reps", "model=null"])
    cli.train()
    assert seen == [["algorithm=reps", "~model"]]


@pytest.mark.parametrize(
    "target,message",
    [
        ("no_such_module.Task", "No module named 'no_such_module' (is its module installed"),
        ("gpreps.tasks.cannon.Nope", "module 'gpreps.tasks.cannon' ("),
    ],
)
def test_a_target_that_cannot_be_imported_is_one_line(target, message):
    with pytest.raises(ConfigError, match=r"task\._target_=") as e:
        _build(OmegaConf.create({"_target_": target}), "task")
    assert message in str(e.value)
    assert "\n" not in str(e.value)
