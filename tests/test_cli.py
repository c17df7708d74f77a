"""The shell entry points. gpreps-train runs as a user would start it (a subprocess) for one
refused run (the real exit status); the run the eval tests read and its other refusals of bad
input run in this process (:func:`tests.helpers.train_in_process`: the same
``gpreps.cli.train``, its exit status, stdout and stderr). gpreps-eval runs in this process."""

import csv
import subprocess
import sys

import pytest

import gpreps.cli as cli
from gpreps.cli import evaluate
from tests.helpers import train_in_process

TRAIN = [sys.executable, "-m", "gpreps.cli"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli") / "run"
    out = train_in_process(
        None,
        "task=cannon",
        "algorithm=reps",
        "trainer.max_episodes=40",
        "trainer.progress=false",
        f"hydra.run.dir={d}",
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


def test_eval_on_a_set_of_the_tasks_own(run_dir, tmp_path, capsys):
    """--set grid: the task's evaluation grid, row for row; an unknown set is one line, exit 2,
    naming the sets there are."""
    out = tmp_path / "grid.csv"
    evaluate([str(run_dir), "--set", "grid", "--out", str(out)])
    rows = list(csv.DictReader(open(out)))
    assert len(rows) == 25  # the cannon's 5 x 5 grid
    assert (rows[0]["distance"], rows[0]["height"]) == ("3.0", "0.0")
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        evaluate([str(run_dir), "--set", "disc", "--out", str(tmp_path / "o.csv")])
    assert e.value.code == 2
    assert "--set 'disc': task CannonTask has the sets ['grid']" in capsys.readouterr().err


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
def test_bad_input_is_named_before_any_episode(tmp_path, capsys, override, message):
    d = tmp_path / "run"
    out = train_in_process(capsys, override, f"hydra.run.dir={d}")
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


def test_a_refused_new_run_leaves_nothing_behind(tmp_path):
    """A config error before the first episode: one line, exit 2, and no folder or log file
    left in the working directory (Hydra makes the run folder before the job starts). A real
    process: the exit status of ``python -m gpreps.cli`` itself, Hydra's log file closed with
    it."""
    out = subprocess.run(
        [*TRAIN, "task=cannon", "seed=abc"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert out.returncode == 2
    assert out.stderr.strip().splitlines()[-1] == "gpreps: error: seed='abc' must be an integer"
    assert list(tmp_path.iterdir()) == []


def test_the_hparams_table_holds_what_defines_the_run(run_dir):
    """HParams columns: task, algorithm, seed, the keys the command line set, and ``run`` (the
    overrides in one string, telling a sweep's jobs apart), not the whole composed config."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import metadata

    ea = EventAccumulator(str(run_dir / "tb"))
    ea.Reload()
    content = ea.PluginTagToContent(metadata.PLUGIN_NAME)
    start = metadata.parse_session_start_info_plugin_data(content[metadata.SESSION_START_INFO_TAG])
    hp = start.hparams
    assert set(hp) == {
        "task",
        "algorithm",
        "seed",
        "trainer.max_episodes",
        "trainer.progress",
        "run",
    }
    assert hp["task"].string_value == "cannon" and hp["algorithm"].string_value == "reps"
    assert hp["trainer.max_episodes"].number_value == 40
    assert hp["run"].string_value.startswith("task=cannon algorithm=reps")
    assert "eval/error" in ea.Tags()["scalars"] and "eval/eval_error" not in ea.Tags()["scalars"]


@pytest.mark.parametrize(
    "override,message",
    [
        ("trainer.max_episode=3", "Could not override 'trainer.max_episode'."),
        ("task=nonexistent", "Available options in 'task': cannon, hockey"),
    ],
)
def test_hydras_own_config_errors_are_one_line_and_exit_2(tmp_path, capsys, override, message):
    """A misspelt key or an unknown option: one line (gpreps: error: ...), exit 2, nothing
    written, as for gpreps's own errors."""
    out = train_in_process(capsys, "task=cannon", override, cwd=tmp_path)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("gpreps: error: ") and message in lines[0]
    assert list(tmp_path.iterdir()) == []
