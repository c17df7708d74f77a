"""The run directory's guarantees and the one-line errors, through the shell entry points
(gpreps-train and gpreps-eval in this process; a sweep's jobs in joblib's worker processes).

* a resume with settings that define another run is refused before anything is written;
* a resume with safe changes (a larger budget, threads, progress, logger) goes on and is
  recorded in the append-only ``.hydra/invocations.jsonl`` with the provenance;
* in a sweep a failed job fails alone: the others finish, the sweep ends with a summary;
* gpreps-eval: bad run directories, files and contexts are one line before any work.
"""

from __future__ import annotations

import csv
import hashlib
import json
from pathlib import Path

import pytest
import torch

from gpreps.cli import evaluate
from gpreps.trainer import load_policy
from tests.helpers import train_in_process

BASE = ["task=cannon", "algorithm=reps", "trainer.progress=false", "logger=none"]


def digest(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` (hidden ones too) with its content hash."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != "cli.log"  # Hydra's job log may gain a line
    }


@pytest.fixture(scope="module")
def cannon_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("rel") / "run"
    out = train_in_process(None, *BASE, "trainer.max_episodes=20", f"hydra.run.dir={d}")
    assert out.returncode == 0, out.stderr
    return d


@pytest.mark.parametrize(
    ("change", "named"),
    [
        ("algorithm=gpreps", "algorithm.source._target_"),
        ("task=throwing", "task._target_"),
        ("seed=3", "seed (0 -> 3)"),
        ("algorithm.learner.epsilon=0.7", "algorithm.learner.epsilon (0.5 -> 0.7)"),
    ],
)
def test_a_resume_with_other_settings_is_refused_and_touches_nothing(
    cannon_run, capsys, change, named
):
    before = digest(cannon_run)
    out = train_in_process(
        capsys, *BASE, "trainer.max_episodes=60", change, f"hydra.run.dir={cannon_run}"
    )
    assert out.returncode == 2
    assert "holds a run started with other settings" in out.stderr and named in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr
    assert digest(cannon_run) == before
    # the run is still a cannon run for gpreps-eval
    assert (
        "_target_: gpreps.tasks.cannon.CannonTask"
        in (cannon_run / ".hydra" / "config.yaml").read_text()
    )


def test_a_resume_with_safe_changes_goes_on_and_is_recorded(tmp_path, capsys):
    d = tmp_path / "run"
    out = train_in_process(capsys, *BASE, "trainer.max_episodes=40", f"hydra.run.dir={d}")
    assert out.returncode == 0, out.stderr
    config = (d / ".hydra" / "config.yaml").read_text()
    out = train_in_process(
        capsys,
        *BASE,
        "trainer.max_episodes=60",
        "trainer.num_threads=2",
        "logger=tensorboard",
        f"hydra.run.dir={d}",
    )
    assert out.returncode == 0, out.stderr
    assert "after 60 real episodes" in out.stdout
    assert (d / ".hydra" / "config.yaml").read_text() == config  # the original, never rewritten
    lines = [json.loads(x) for x in (d / ".hydra" / "invocations.jsonl").read_text().splitlines()]
    assert len(lines) == 2
    assert lines[0]["changed"] == {}
    changed = lines[1]["changed"]
    assert changed["trainer.max_episodes"] == [40, 60]
    assert changed["trainer.num_threads"] == [1, 2]
    assert any(k.startswith("logger.") for k in changed)
    for key in ("gpreps", "torch", "gpytorch", "pybullet", "command", "git_commit", "time"):
        assert key in lines[1], key
    assert lines[1]["torch_threads"] == 2 and "trainer.max_episodes=60" in lines[1]["command"]


def test_a_failed_job_fails_alone_and_the_sweep_reports_it(tmp_path, capsys):
    """The sweep runs in this process; its two jobs run in joblib's worker processes."""
    sweep = tmp_path / "sweep"
    out = train_in_process(
        capsys,
        "-m",
        *BASE,
        "algorithm.learner.epsilon=0,0.5",
        "trainer.max_episodes=40",
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
        f"hydra.sweep.dir={sweep}",
    )
    assert out.returncode == 2
    assert "1 job(s) of the sweep" in out.stderr and "epsilon=0 is out of range" in out.stderr
    bad = next(sweep.glob("*epsilon=0,*"))
    good = next(sweep.glob("*epsilon=0.5,*"))
    assert "epsilon=0 is out of range" in (bad / "error.txt").read_text()
    for name in ("metrics.csv", "checkpoint.pt", "policy.pt"):
        assert (good / name).is_file(), name
    assert not (good / "error.txt").exists()
    assert len(list((good / "episodes").glob("*.pt"))) == 40


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("seed=abc", "seed='abc' must be an integer"),
        ("algorithm.episodes_per_update=0", "algorithm.episodes_per_update=0 is out of range"),
        ("algorithm.max_episodes=5", "exceeds the budget algorithm.max_episodes=5"),
        ("trainer.max_episodes=5", "exceeds the budget trainer.max_episodes=5"),
    ],
)
def test_config_errors_name_the_key_the_user_set(tmp_path, capsys, override, message):
    d = tmp_path / "run"
    out = train_in_process(capsys, *BASE, override, f"hydra.run.dir={d}")
    assert out.returncode == 2
    assert message in out.stderr and "Traceback" not in out.stderr
    assert not (d / ".hydra").exists() and not (d / "episodes").exists()


def gpreps_eval(capsys, *argv) -> tuple[int, str]:
    """gpreps-eval in this process: (exit status, stderr)."""
    try:
        evaluate([str(a) for a in argv])
        code = 0
    except SystemExit as e:
        code = int(e.code)
    return code, capsys.readouterr().err


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_eval_creates_the_output_folder_and_writes_the_omegas(cannon_run, tmp_path, capsys):
    ctx = write(tmp_path / "c.csv", "distance,height\n4.0,1.0\n6.0,0.5\n")
    out_csv = tmp_path / "new" / "folder" / "eval.csv"
    code, err = gpreps_eval(capsys, cannon_run, "--contexts", ctx, "--out", out_csv)
    assert code == 0, err
    rows = list(csv.DictReader(open(out_csv)))
    assert len(rows) == 2 and {"omega_0", "omega_1"} <= set(rows[0])


@pytest.mark.parametrize(
    ("what", "message"),
    [
        ("file", "is a file, not a gpreps-train run directory"),
        ("no_hydra", "has no .hydra/config.yaml"),
        ("random_policy", "cannot be loaded safely"),
        ("outside", "lie outside the task's box (distance in [3, 8], height in [0, 2])"),
        ("nan", "are not finite numbers"),
        ("out_is_dir", "is a directory"),
    ],
)
def test_eval_bad_input_is_one_line_before_any_work(cannon_run, tmp_path, capsys, what, message):
    ctx = write(tmp_path / "c.csv", "distance,height\n4.0,1.0\n")
    run_dir, out_csv = cannon_run, tmp_path / "e.csv"
    if what == "file":
        run_dir = cannon_run / "policy.pt"
    elif what == "no_hydra":
        run_dir = tmp_path
    elif what == "random_policy":
        run_dir = tmp_path / "broken"
        (run_dir / ".hydra").mkdir(parents=True)
        (run_dir / ".hydra" / "config.yaml").write_text(
            (cannon_run / ".hydra" / "config.yaml").read_text()
        )
        (run_dir / "policy.pt").write_bytes(bytes(range(256)) * 8)
    elif what == "outside":
        ctx = write(tmp_path / "c.csv", "distance,height\n40.0,1.0\n")
    elif what == "nan":
        ctx = write(tmp_path / "c.csv", "distance,height\n4.0,1.0\nnan,1.0\n")
    elif what == "out_is_dir":
        out_csv = tmp_path
    code, err = gpreps_eval(capsys, run_dir, "--contexts", ctx, "--out", out_csv)
    assert code == 2
    assert message in err and len(err.strip().splitlines()) == 1
    assert "weights_only" not in err
    assert what == "out_is_dir" or not out_csv.exists()


def test_eval_extrapolates_only_when_asked(cannon_run, tmp_path, capsys):
    ctx = write(tmp_path / "c.csv", "distance,height\n40.0,1.0\n")
    out_csv = tmp_path / "e.csv"
    args = (cannon_run, "--contexts", ctx, "--out", out_csv, "--allow-extrapolation")
    code, err = gpreps_eval(capsys, *args)
    assert code == 0 and "warning" in err and "extrapolates" in err
    assert out_csv.is_file()


def test_open_run_takes_another_forward_model_graph(tmp_path):
    """open_run(model=NAME): conf/model/NAME.yaml's graph in place of the one the run was
    started with (here: the cannon's own, without the run's override of a node's max_points)."""
    from gpreps.config import open_run

    d = tmp_path / "run"
    args = ["task=cannon", "algorithm=gpreps", "trainer.progress=false", "logger=none"]
    small = [
        "algorithm.initial_episodes=3",
        "algorithm.source.num_samples=20",
        "algorithm.source.num_trajectories=2",
        "model.nodes.flight.max_points=300",
    ]
    out = train_in_process(None, *args, *small, "trainer.max_episodes=4", f"hydra.run.dir={d}")
    assert out.returncode == 0, out.stderr
    before = digest(d)
    assert open_run(d).source.graph["flight"].max_points == 300
    assert open_run(d, model="cannon").source.graph["flight"].max_points == 2000
    assert digest(d) == before


def test_open_run_rebuilds_a_run_with_overrides_and_writes_nothing(cannon_run):
    """The experiment scripts' view of a run: its config with KEY=VALUE overrides, logger off,
    its episodes and policy loaded, not a byte of the run directory changed."""
    from gpreps.config import open_run
    from gpreps.loggers import NullLogger

    before = digest(cannon_run)
    tr = open_run(cannon_run, ["algorithm.learner.epsilon=0.7"])
    assert tr.learner.epsilon == 0.7 and isinstance(tr.logger, NullLogger)
    assert len(tr.store.episodes) == 20
    saved = load_policy(cannon_run / "policy.pt")
    assert torch.equal(tr.policy.a, saved.a) and torch.equal(tr.policy.Sigma, saved.Sigma)
    del tr
    assert digest(cannon_run) == before
