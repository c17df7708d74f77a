"""A task written outside the package, trained and evaluated as a user would (docs/own_task.md).

The user's folder (a copy of tests/outside_task/ in a temp dir: ``reach_task.py``,
``conf/task/reach.yaml``, ``conf/model/reach.yaml``) is added with ``--config-dir conf`` and made
importable with ``PYTHONPATH``; the console scripts run in subprocesses, so nothing of the test
process (its sys.path, its cwd) helps. A user's mistakes end in one ``error:`` line, no traceback.
"""

from __future__ import annotations

import csv
import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hydra.utils import instantiate
from omegaconf import OmegaConf

from gpreps.testing import check_task

FIXTURE = Path(__file__).resolve().parent / "outside_task"
BIN = Path(sys.executable).parent
SMALL = ["logger=none", "trainer.progress=false"]


def _script(name: str) -> str:
    path = BIN / name
    if not path.exists():
        pytest.skip(f"console script {name} not installed beside {sys.executable}")
    return str(path)


def _env(pythonpath: Path | None) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    return env


@pytest.fixture(scope="module")
def user(tmp_path_factory) -> Path:
    """The user's project folder, outside the package tree; ``reach_free`` is the same task
    with no ``conf/model/reach_free.yaml``."""
    d = tmp_path_factory.mktemp("user") / "my_project"
    shutil.copytree(FIXTURE, d, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(d / "conf" / "task" / "reach.yaml", d / "conf" / "task" / "reach_free.yaml")
    return d


def train(user: Path, *overrides: str) -> subprocess.CompletedProcess:
    cmd = [_script("gpreps-train"), "--config-dir", "conf", *overrides]
    return subprocess.run(
        cmd, cwd=user, env=_env(user), capture_output=True, text=True, timeout=300
    )


def assert_one_line_error(out: subprocess.CompletedProcess, prog: str, message: str) -> None:
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
    errors = [line for line in out.stderr.splitlines() if "error" in line.lower()]
    assert len(errors) == 1 and errors[0].startswith(f"{prog}: error: "), out.stderr
    assert message in errors[0]


@pytest.fixture(scope="module")
def reps_run(user) -> Path:
    run = user / "outputs" / "reps"
    out = train(
        user,
        "task=reach_free",
        "algorithm=reps",
        "trainer.max_episodes=40",
        *SMALL,
        f"hydra.run.dir={run}",
    )
    assert out.returncode == 0, out.stderr
    assert "gpreps: after 40 real episodes" in out.stdout
    return run


def test_the_fixture_task_keeps_the_contract():
    spec = importlib.util.spec_from_file_location("_user_reach_task", FIXTURE / "reach_task.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    check_task(module.ReachTask())  # with a least-squares default graph
    graph = instantiate(OmegaConf.load(FIXTURE / "conf" / "model" / "reach.yaml"))
    check_task(module.ReachTask(), graph=graph)  # with the user's conf/model/reach.yaml


def test_reps_trains_a_task_without_a_model_yaml(reps_run):
    rows = list(csv.DictReader(open(reps_run / "metrics.csv")))
    assert int(float(rows[-1]["episode"])) == 40
    assert float(rows[-1]["eval_error"]) < float(rows[0]["eval_error"])


def test_gpreps_eval_runs_the_users_task(reps_run, user, tmp_path):
    contexts = tmp_path / "contexts.csv"
    contexts.write_text("target\n0.7\n1.2\n")
    out_csv = tmp_path / "out.csv"
    out = subprocess.run(
        [_script("gpreps-eval"), str(reps_run), "--contexts", str(contexts), "--out", str(out_csv)],
        cwd=tmp_path,
        env=_env(user),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    rows = list(csv.DictReader(open(out_csv)))
    assert [r["target"] for r in rows] == ["0.7", "1.2"]
    # without the user's folder on PYTHONPATH, the task cannot be rebuilt: one line
    out = subprocess.run(
        [_script("gpreps-eval"), str(reps_run), "--contexts", str(contexts), "--out", str(out_csv)],
        cwd=tmp_path,
        env=_env(None),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert_one_line_error(
        out,
        "gpreps-eval",
        "task._target_='reach_task.ReachTask' cannot be imported: "
        "No module named 'reach_task' (is its module installed, or its folder on PYTHONPATH?)",
    )


def test_gpreps_learns_the_users_model_yaml(user):
    run = user / "outputs" / "gpreps"
    out = train(
        user,
        "task=reach",
        "algorithm=gpreps",
        "trainer.max_episodes=12",
        "algorithm.source.num_samples=50",
        "algorithm.source.num_trajectories=5",
        *SMALL,
        f"hydra.run.dir={run}",
    )
    assert out.returncode == 0, out.stderr
    assert "gpreps: after 12 real episodes" in out.stdout
    assert "plant:" in (run / ".hydra" / "config.yaml").read_text()  # conf/model/reach.yaml


MISTAKES = {
    "no model YAML": (
        ["task=reach_free", "algorithm=gpreps"],
        "conf/model/reach_free.yaml is not on the config search path",
    ),
    "model null": (["task=reach", "algorithm=gpreps", "model=null"], "model=null removed it"),
    "unimportable task": (
        ["task=reach", "algorithm=reps", "task._target_=not_on_path.ReachTask"],
        "task._target_='not_on_path.ReachTask' cannot be imported: No module named 'not_on_path'",
    ),
}


def test_a_users_mistake_is_one_line(user, tmp_path):
    """Each mistake of MISTAKES (run side by side: each is a process start, no episode)."""
    procs = {}
    for name, (overrides, _) in MISTAKES.items():
        cmd = [_script("gpreps-train"), "--config-dir", "conf", *overrides, *SMALL]
        cmd.append(f"hydra.run.dir={tmp_path / name.replace(' ', '_')}")
        procs[name] = subprocess.Popen(
            cmd,
            cwd=user,
            env=_env(user),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
    for name, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=300)
        out = subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)
        assert_one_line_error(out, "gpreps", MISTAKES[name][1])
        assert not (tmp_path / name.replace(" ", "_") / "episodes").exists(), name
