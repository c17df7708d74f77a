"""A task written outside the package, trained and evaluated as a user would (docs/own_task.md).

The user's folder is docs/own_task.md's example as written: every fenced code block that starts
with ``# my_project/<path>`` is written to ``<tmp>/my_project/<path>`` (``my_task.py``,
``test_my_task.py``, ``conf/task/my_task.yaml``, ``conf/model/my_task.yaml``), so the page and
the working code cannot part. Its own tests run under pytest from another directory; its folder
is added with ``--config-dir conf`` and made importable with ``PYTHONPATH``; gpreps-eval and one
mistake run as console scripts in subprocesses, so nothing of the test process (its sys.path,
its cwd) helps; the two training runs and the other mistakes run gpreps-train in this process
(:func:`tests.helpers.train_in_process`, in the user's folder, the folder on ``sys.path`` for the
call only). A user's mistakes end in one ``error:`` line, no traceback.
"""

from __future__ import annotations

import csv
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from gpreps.config import CONF_DIR
from tests.helpers import train_in_process

DOC = Path(__file__).resolve().parents[1] / "docs" / "own_task.md"
#: a fenced block of the user's folder: its first line ``# my_project/<path>`` names the file
FILE_BLOCK = re.compile(r"^```[a-z]*\n(# my_project/(\S+)\n.*?)^```$", re.M | re.S)
FILES = {"my_task.py", "test_my_task.py", "conf/task/my_task.yaml", "conf/model/my_task.yaml"}
BIN = Path(sys.executable).parent
SMALL = ["logger=none", "trainer.progress=false"]


def doc_files() -> dict[str, str]:
    """``{path: text}`` of docs/own_task.md's blocks of the user's folder."""
    return {path: text for text, path in FILE_BLOCK.findall(DOC.read_text())}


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
    """The user's project folder as docs/own_task.md writes it, outside the package tree;
    ``my_task_free`` is the same task with no ``conf/model/my_task_free.yaml``."""
    d = tmp_path_factory.mktemp("user") / "my_project"
    for path, text in doc_files().items():
        (d / path).parent.mkdir(parents=True, exist_ok=True)
        (d / path).write_text(text)
    task = d / "conf" / "task"
    if (task / "my_task.yaml").exists():
        shutil.copy(task / "my_task.yaml", task / "my_task_free.yaml")
    return d


def train(user: Path, *overrides: str, capsys=None) -> subprocess.CompletedProcess:
    """``gpreps-train --config-dir conf OVERRIDES`` in ``user`` in this process, ``user`` on
    ``sys.path`` as ``PYTHONPATH`` puts it; the user's modules are forgotten after."""
    before = set(sys.modules)
    sys.path.insert(0, str(user))
    try:
        return train_in_process(capsys, "--config-dir", "conf", *overrides, cwd=user)
    finally:
        sys.path.remove(str(user))
        for name in set(sys.modules) - before:
            if getattr(sys.modules[name], "__file__", None) and str(user) in str(
                sys.modules[name].__file__
            ):
                del sys.modules[name]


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
        "task=my_task_free",
        "algorithm=reps",
        "trainer.max_episodes=40",
        *SMALL,
        f"hydra.run.dir={run}",
    )
    assert out.returncode == 0, out.stderr
    assert "gpreps: after 40 real episodes" in out.stdout
    return run


def test_the_doc_writes_the_whole_folder():
    assert set(doc_files()) == FILES


def test_the_docs_model_yaml_has_the_shipped_form(user):
    """Each GP node's ``gp`` is a factory as in gpreps' own conf/model/ (``_target_``,
    ``_partial_: true``), not the plain dict of options GPNode also takes."""
    shipped = OmegaConf.load(Path(CONF_DIR) / "model" / "cannon.yaml").nodes.release
    for name, node in OmegaConf.load(user / "conf" / "model" / "my_task.yaml").nodes.items():
        assert node._target_ == shipped._target_, name
        assert (node.gp._target_, node.gp._partial_) == (shipped.gp._target_, True), name


def test_the_docs_own_tests_pass(user, tmp_path):
    """test_my_task.py as a user runs it: from another directory, no PYTHONPATH (pytest puts
    the test's folder on sys.path; the YAMLs are found from ``__file__``)."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider"]
    out = subprocess.run(
        [*cmd, str(user / "test_my_task.py")],
        cwd=tmp_path,
        env=_env(None),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert "2 passed" in out.stdout, out.stdout


def test_reps_trains_a_task_without_a_model_yaml(reps_run):
    rows = list(csv.DictReader(open(reps_run / "metrics.csv")))
    assert int(float(rows[-1]["episode"])) == 40
    assert float(rows[-1]["eval_error"]) < float(rows[0]["eval_error"])


def test_gpreps_eval_runs_the_users_task(reps_run, user, tmp_path):
    contexts = tmp_path / "contexts.csv"
    contexts.write_text("target\n0.7\n1.2\n")
    out_csv, no_csv = tmp_path / "out.csv", tmp_path / "none.csv"
    # with the user's folder on PYTHONPATH and without it (the task cannot be rebuilt: one
    # line), side by side: each is a process start and one small evaluation
    procs = [
        subprocess.Popen(
            [_script("gpreps-eval"), str(reps_run), "--contexts", str(contexts), "--out", str(o)],
            cwd=tmp_path,
            env=_env(pythonpath),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for o, pythonpath in ((out_csv, user), (no_csv, None))
    ]
    outputs = [p.communicate(timeout=300) for p in procs]
    ran, refused = (
        subprocess.CompletedProcess(p.args, p.returncode, *o) for p, o in zip(procs, outputs)
    )
    assert ran.returncode == 0, ran.stderr
    rows = list(csv.DictReader(open(out_csv)))
    assert [r["target"] for r in rows] == ["0.7", "1.2"]
    assert not no_csv.exists()
    message = (
        "task._target_='my_task.MyTask' cannot be imported: "
        "No module named 'my_task' (is its module installed, or its folder on PYTHONPATH?)"
    )
    assert_one_line_error(refused, "gpreps-eval", message)
    assert message in DOC.read_text()  # as the page's table says


def test_gpreps_learns_the_users_model_yaml(user, capsys):
    run = user / "outputs" / "gpreps"
    out = train(
        user,
        "task=my_task",
        "algorithm=gpreps",
        "trainer.max_episodes=12",
        "algorithm.source.num_samples=50",
        "algorithm.source.num_trajectories=5",
        *SMALL,
        f"hydra.run.dir={run}",
        capsys=capsys,
    )
    assert out.returncode == 0, out.stderr
    assert "gpreps: after 12 real episodes" in out.stdout
    assert "plant:" in (run / ".hydra" / "config.yaml").read_text()  # conf/model/my_task.yaml


MISTAKES = {
    "no model YAML": (
        ["task=my_task_free", "algorithm=gpreps"],
        "conf/model/my_task_free.yaml is not on the config search path",
    ),
    "model null": (["task=my_task", "algorithm=gpreps", "model=null"], "model=null removed it"),
    "unimportable task": (
        ["task=my_task", "algorithm=reps", "task._target_=not_on_path.MyTask"],
        "task._target_='not_on_path.MyTask' cannot be imported: No module named 'not_on_path'",
    ),
}


@pytest.mark.parametrize("name", list(MISTAKES))
def test_a_users_mistake_is_one_line(user, tmp_path, capsys, name):
    """Each mistake of MISTAKES, no episode; the unimportable task through the console script
    (a process of its own, only the user's folder on PYTHONPATH), the others in this process."""
    overrides, message = MISTAKES[name]
    run = f"hydra.run.dir={tmp_path / 'run'}"
    if name == "unimportable task":
        cmd = [_script("gpreps-train"), "--config-dir", "conf", *overrides, *SMALL, run]
        out = subprocess.run(
            cmd, cwd=user, env=_env(user), capture_output=True, text=True, timeout=300
        )
    else:
        out = train(user, *overrides, *SMALL, run, capsys=capsys)
    assert_one_line_error(out, "gpreps", message)
    assert not (tmp_path / "run" / "episodes").exists(), name
