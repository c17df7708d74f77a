"""The install path outside the test suite's own venv: `make install`'s torch index
(TORCH_INDEX), docker/Dockerfile (CPU torch in the .venv only, checked at build time) and
.dockerignore. Text and `make -n` only: no network, no docker."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CPU_INDEX = "https://download.pytorch.org/whl/cpu"
PIP = ".venv/bin/python -m pip"
#: what `make install` runs on a fresh clone without TORCH_INDEX (as before TORCH_INDEX existed)
DEFAULT_INSTALL = [
    "test -x .venv/bin/python || python3 -m venv .venv",
    f"{PIP} install --quiet -c constraints.txt --upgrade pip",
    f"{PIP} install --quiet -c constraints.txt torch==2.13.0",
    "touch .venv/.torch",
    f'{PIP} install --quiet -c constraints.txt -e ".[test]"',
    "touch .venv/.installed",
]
TORCH_STEP = 2  # index of the torch install in DEFAULT_INSTALL


# -- Makefile ---------------------------------------------------------------------------------
def _make_n(
    tmp_path: Path,
    *args: str,
    env: dict[str, str] | None = None,
    target: str = "install",
    installed: bool = False,
) -> list[str]:
    """The commands `make -n TARGET ARGS` prints in a copy of the Makefile with no .venv (so
    the install rule runs) or, ``installed``, with the stamps a finished `make install` leaves
    (each newer than its prerequisites), in an environment without the caller's make
    variables."""
    make = shutil.which("make")
    if make is None:
        pytest.skip("no make")
    work = tmp_path / "repo"
    work.mkdir(exist_ok=True)
    shutil.copy(ROOT / "Makefile", work / "Makefile")
    for name in ("pyproject.toml", "constraints.txt"):  # the install rule's prerequisites
        (work / name).touch()
    if installed:
        (work / ".venv").mkdir(exist_ok=True)
        now = time.time()
        ages = {"pyproject.toml": 300, "constraints.txt": 300, ".venv/.torch": 200}
        for name, age in {**ages, ".venv/.installed": 100}.items():  # seconds ago
            (work / name).touch()
            os.utime(work / name, (now - age, now - age))
    clean = {
        k: v
        for k, v in os.environ.items()
        if k not in {"MAKEFLAGS", "MFLAGS", "MAKELEVEL", "MAKEOVERRIDES", "TORCH_INDEX", "PYTHON"}
    }
    out = subprocess.run(
        [make, "-n", target, *args],
        cwd=work,
        env={**clean, **(env or {})},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    return [line for line in out.stdout.splitlines() if line.strip()]


def test_make_install_without_torch_index_is_unchanged(tmp_path):
    assert _make_n(tmp_path) == DEFAULT_INSTALL
    assert _make_n(tmp_path, "TORCH_INDEX=") == DEFAULT_INSTALL
    assert _make_n(tmp_path, "TORCH_INDEX= ") == DEFAULT_INSTALL  # blank counts as unset


@pytest.mark.parametrize("how", ["command line", "environment"])
def test_make_install_passes_torch_index_to_the_torch_step_only(tmp_path, how):
    index = "https://example.invalid/whl/cpu"
    if how == "command line":
        cmds = _make_n(tmp_path, f"TORCH_INDEX={index}")
    else:
        cmds = _make_n(tmp_path, env={"TORCH_INDEX": index})
    expected = list(DEFAULT_INSTALL)
    # --index-url, not --extra-index-url: PyPI's (CUDA) torch must not be a candidate
    expected[TORCH_STEP] = (
        f"{PIP} install --quiet --index-url {index} -c constraints.txt torch==2.13.0"
    )
    assert cmds == expected
    assert sum("index-url" in c for c in cmds) == 1  # gpreps' own deps: the usual indexes


def test_the_torch_pin_admits_the_cpu_wheel():
    """constraints.txt's pin (used with the CPU index) accepts the index's `+cpu` build: PEP 440
    ignores a candidate's local label when the specifier has none."""
    # packaging: pytest's own dependency (not imported by name, so not one to declare)
    Requirement = pytest.importorskip("packaging.requirements").Requirement
    pins = [
        Requirement(line)
        for line in (ROOT / "constraints.txt").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    (torch,) = [r for r in pins if r.name == "torch"]
    assert torch.specifier.contains("2.13.0+cpu") and torch.specifier.contains("2.13.0")
    assert "2.13.0" in DEFAULT_INSTALL[TORCH_STEP] and str(torch.specifier) == "==2.13.0"


# -- docker/Dockerfile ------------------------------------------------------------------------
def _dockerfile_runs() -> list[str]:
    """The shell commands of the Dockerfile's RUN instructions, continuation lines joined."""
    text = (ROOT / "docker" / "Dockerfile").read_text()
    lines = [line for line in text.splitlines() if not line.lstrip().startswith("#")]
    joined = re.sub(r"\\\n", " ", "\n".join(lines))
    return [m.group(1).strip() for m in re.finditer(r"^\s*RUN\s+(.*)$", joined, re.M)]


def _shell_commands(run: str) -> list[list[str]]:
    """The simple commands of one RUN (split on && || ; |), as words."""
    lexer = shlex.shlex(run, posix=True, punctuation_chars="&|;")
    lexer.whitespace_split = True
    commands, current = [], []
    for token in lexer:
        if set(token) <= set("&|;"):
            commands.append(current)
            current = []
        else:
            current.append(token)
    return [c for c in [*commands, current] if c]


def _pip_installs(run: str) -> list[list[str]]:
    found = []
    for words in _shell_commands(run):
        w = [Path(x).name if i == 0 else x for i, x in enumerate(words)]
        if ("install" in w and w[0] in {"pip", "pip3"}) or (
            "-m" in w and w[w.index("-m") + 1 : w.index("-m") + 3] == ["pip", "install"]
        ):
            found.append(words)
    return found


def test_dockerfile_installs_nothing_outside_the_venv():
    runs = _dockerfile_runs()
    assert runs, "no RUN in docker/Dockerfile"
    outside = [
        " ".join(words)
        for run in runs
        for words in _pip_installs(run)
        if not words[0].startswith(".venv/")
    ]
    assert not outside, f"pip install outside the .venv (the system Python): {outside}"
    assert not [r for r in runs if re.search(r"\btorch==", r)], "torch installed by hand"


def test_dockerfile_installs_torch_in_a_layer_before_the_code():
    """`make torch` runs before `COPY . .` (only the Makefile and constraints.txt copied): a
    code edit rebuilds from the COPY on and does not reinstall torch."""
    text = (ROOT / "docker" / "Dockerfile").read_text()
    lines = [x for x in text.splitlines() if x.strip() and not x.lstrip().startswith("#")]
    torch_at = next(i for i, x in enumerate(lines) if "make torch" in x)
    copy_all = next(i for i, x in enumerate(lines) if re.match(r"COPY\b.*\s\.\s+\.$", x))
    early = [x for x in lines[:torch_at] if x.startswith("COPY")]
    assert torch_at < copy_all and early, (torch_at, copy_all)
    assert all(set(x.split()[-3:-1]) <= {"Makefile", "constraints.txt"} for x in early), early
    assert re.search(r"^USER\s+\w+", text, re.M), "the image runs as root"
    assert "VOLUME" in text and "GPREPS_GIT_COMMIT" in text


def test_dockerfile_make_install_takes_the_cpu_index(tmp_path):
    makes = [
        words for run in _dockerfile_runs() for words in _shell_commands(run) if words[0] == "make"
    ]
    assert [m[1] for m in makes] == ["torch", "install"], makes
    args = makes[1][2:]
    assert makes[0][2:] == args, makes  # the same index and Python for both
    assert f"TORCH_INDEX={CPU_INDEX}" in args and "PYTHON=python" in args, args
    # what make does with them: the image's Python for the venv, the CPU index for torch alone
    cmds = _make_n(tmp_path, *args)
    assert cmds[0] == "test -x .venv/bin/python || python -m venv .venv"
    assert cmds[TORCH_STEP] == (
        f"{PIP} install --quiet --index-url {CPU_INDEX} -c constraints.txt torch==2.13.0"
    )
    assert cmds[TORCH_STEP + 1] == DEFAULT_INSTALL[TORCH_STEP + 1]


def test_dockerfile_default_command_runs_the_tests_without_installing(tmp_path):
    """`docker run gpreps` (the image's CMD, in exec form) is a make target that, in the
    finished image (the stamps `RUN make install` left), runs pytest in the .venv and installs
    nothing (a container may have no network), as the README says."""
    text = (ROOT / "docker" / "Dockerfile").read_text()
    (cmd,) = re.findall(r"^CMD\s+(.*)$", text, re.M)
    words = json.loads(cmd)
    assert len(words) == 2 and words[0] == "make", words
    cmds = _make_n(tmp_path, target=words[1], installed=True)
    assert not [c for c in cmds if "pip" in c or "venv" in c.split()], cmds
    assert [c for c in cmds if c.startswith(".venv/bin/python -m pytest")], cmds
    readme = " ".join((ROOT / "README.md").read_text().split())
    assert f"its default command is `{' '.join(words)}`" in readme


def _fake_venv(tmp_path: Path, torch_version: str, cuda: str | None, packages: list[str]):
    """A .venv/bin/python that runs this interpreter with stand-in torch and pip modules."""
    fake = tmp_path / "fake"
    (fake / "torch").mkdir(parents=True)
    (fake / "torch" / "__init__.py").write_text(
        f"__version__ = {torch_version!r}\nclass version:\n    cuda = {cuda!r}\n"
    )
    (fake / "pip").mkdir()
    (fake / "pip" / "__init__.py").write_text("")
    (fake / "pip" / "__main__.py").write_text(
        f"import sys\nassert sys.argv[1:] == ['list', '--format=freeze'], sys.argv\n"
        f"print({chr(10).join(packages)!r})\n"
    )
    bindir = tmp_path / ".venv" / "bin"
    bindir.mkdir(parents=True)
    python = bindir / "python"
    python.write_text(
        f'#!/bin/sh\nPYTHONPATH={shlex.quote(str(fake))} exec {sys.executable} "$@"\n'
    )
    python.chmod(0o755)


@pytest.mark.parametrize(
    "torch_version,cuda,packages,ok",
    [
        ("2.13.0+cpu", None, ["numpy==2.3.0", "torch==2.13.0+cpu"], True),
        ("2.13.0", None, ["torch==2.13.0"], True),  # macOS: the CPU index has no +cpu label
        ("2.13.0", "12.8", ["torch==2.13.0"], False),  # PyPI's CUDA build
        ("2.13.0+cu128", "12.8", ["torch==2.13.0+cu128"], False),
        ("2.13.0+cpu", None, ["nvidia-cublas-cu12==12.8.4.1", "torch==2.13.0+cpu"], False),
    ],
)
def test_dockerfile_build_check_rejects_cuda_torch(tmp_path, torch_version, cuda, packages, ok):
    """The image's build-time check, run as the image's /bin/sh would, on stand-in venvs."""
    checks = [r for r in _dockerfile_runs() if "torch.version.cuda" in r]
    assert len(checks) == 1, "no build-time check of the .venv's torch in docker/Dockerfile"
    assert "nvidia" in checks[0] and "pip list" in checks[0]
    _fake_venv(tmp_path, torch_version, cuda, packages)
    out = subprocess.run(
        ["sh", "-c", checks[0]], cwd=tmp_path, capture_output=True, text=True, timeout=60
    )
    assert (out.returncode == 0) == ok, (out.returncode, out.stdout, out.stderr)
    if not ok:
        assert "CUDA torch" in out.stderr or "nvidia" in out.stderr


# -- .dockerignore ----------------------------------------------------------------------------
def test_dockerignore_keeps_local_artefacts_out_of_the_context():
    path = ROOT / ".dockerignore"
    assert path.exists(), "no .dockerignore: COPY . . copies the host's .venv into the image"
    patterns = {
        line.strip().strip("/")
        for line in path.read_text().splitlines()
        if line.strip() and not line.lstrip().startswith(("#", "!"))
    }
    for name in (".venv", "outputs", "multirun", ".git", ".whl", ".pytest_cache", ".ruff_cache"):
        assert name in patterns, name
    assert "**/__pycache__" in patterns  # a bare __pycache__ matches only at the context root
    assert "*.egg-info" in patterns or "**/*.egg-info" in patterns
    negated = [line for line in path.read_text().splitlines() if line.startswith("!")]
    assert not negated, negated
    # what the image needs stays in
    for needed in ("Makefile", "constraints.txt", "pyproject.toml", "gpreps", "conf", "tests"):
        assert needed not in patterns, needed


def test_provenance_without_a_checkout_takes_the_images_commit(monkeypatch, tmp_path):
    """In the Docker image (no .git) a run records GPREPS_GIT_COMMIT, the build argument."""
    import gpreps
    from gpreps import config

    fake = tmp_path / "site" / "gpreps"
    fake.mkdir(parents=True)
    monkeypatch.setattr(gpreps, "__file__", str(fake / "__init__.py"))  # no .git beside it
    monkeypatch.setenv("GPREPS_GIT_COMMIT", "abc123")
    assert config.provenance()["git_commit"] == "abc123"
    monkeypatch.delenv("GPREPS_GIT_COMMIT")
    assert config.provenance()["git_commit"] is None
