"""Packaging: what pyproject.toml declares against what the code imports, and (slow) a wheel
installed elsewhere running a job from another directory, without the source tree."""

from __future__ import annotations

import ast
import importlib.metadata
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
from setuptools import find_packages

from gpreps.config import CONF_DIR

try:
    import tomllib
except ImportError:  # Python 3.10
    tomllib = pytest.importorskip("tomli")

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())

#: needed at run time but not imported by name: torch.utils.tensorboard needs tensorboard (the
#: default logger)
RUNTIME_ONLY = {"tensorboard"}
#: imported only where present, never installed from a registry (bolero: gpreps.bench, a checkout)
UNDECLARED = {"bolero"}


def _canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _requirement_name(req: str) -> str:
    return _canonical(re.match(r"[A-Za-z0-9_.-]+", req).group(0))


def _declared(group: str | None = None) -> set[str]:
    project = PYPROJECT["project"]
    reqs = project["dependencies"] if group is None else project["optional-dependencies"][group]
    return {_requirement_name(r) for r in reqs}


def _imported_distributions(folder: Path) -> dict[str, set[str]]:
    """{distribution: files} of the top-level imports (any depth, lazy ones too) of ``folder``
    that are neither the standard library nor local modules of the repository."""
    scripts = [p.stem for d in ("tests", "experiments") for p in (ROOT / d).rglob("*.py")]
    local = {"gpreps", "tests", "experiments", *scripts}  # e.g. experiments' scripts, fixtures
    dists = importlib.metadata.packages_distributions()
    found: dict[str, set[str]] = {}
    for path in folder.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for top in {n.split(".")[0] for n in names}:
                if top in sys.stdlib_module_names or top in local or top == "__future__":
                    continue
                for dist in dists.get(top, [top]):
                    found.setdefault(_canonical(dist), set()).add(str(path.relative_to(ROOT)))
    return found


#: modules of gpreps/ that belong to an extra (they import its packages lazily)
EXTRA_MODULES = {
    "hockey": {
        "gpreps/sim/hockey_scene.py",
        "gpreps/tasks/hockey/__init__.py",
        "gpreps/tasks/hockey/demo.py",
        "gpreps/tasks/hockey/forward_model.py",
        "gpreps/tasks/hockey/legacy.py",
        "gpreps/tasks/hockey/task.py",
        "gpreps/bench/hockey.py",
    },
}


def test_library_dependencies_are_what_gpreps_imports():
    found = {
        d: f for d, f in _imported_distributions(ROOT / "gpreps").items() if d not in UNDECLARED
    }
    extra_files = set().union(*EXTRA_MODULES.values())
    imported = {d for d, files in found.items() if files - extra_files}
    declared = _declared()
    assert imported | RUNTIME_ONLY == declared, (
        f"imported by gpreps/ but not declared: {sorted(imported - declared)}; declared but "
        f"not imported: {sorted(declared - imported - RUNTIME_ONLY)} (move those to an extra)"
    )
    for extra, files in EXTRA_MODULES.items():
        only_there = {d for d, f in found.items() if f <= files and d not in declared}
        assert only_there == _declared(extra), (extra, sorted(only_there))


def _imported_modules(path: Path) -> set[str]:
    """Every absolute module an import statement of ``path`` names (``from a import b``: ``a``
    and ``a.b``), lazy ones too."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
    return out


def test_nothing_below_the_entry_point_imports_it():
    """gpreps.cli parses the command line; the library, its benchmarks and the experiments'
    scripts compose runs through gpreps.config (the composition root), never through the CLI."""
    cli = ROOT / "gpreps" / "cli.py"
    offenders = [
        str(path.relative_to(ROOT))
        for folder in ("gpreps", "experiments")
        for path in (ROOT / folder).rglob("*.py")
        if path != cli and "gpreps.cli" in _imported_modules(path)
    ]
    assert offenders == []


def test_the_library_leaves_the_matplotlib_backend_to_its_caller():
    """No module of gpreps/ but the entry point picks a backend (matplotlib.use)."""
    calls = [
        f"{path.relative_to(ROOT)}:{node.lineno}"
        for path in (ROOT / "gpreps").rglob("*.py")
        for node in ast.walk(ast.parse(path.read_text(), str(path)))
        if isinstance(node, ast.Call)
        and isinstance(node.func, ast.Attribute)
        and node.func.attr == "use"
        and isinstance(node.func.value, ast.Name)
        and node.func.value.id == "matplotlib"
    ]
    assert calls == []


def test_the_hockey_extra_is_not_imported_by_import_gpreps():
    """Not by the entry points, nor by the hockey modules themselves: pybullet and
    pytorch-kinematics load when a hockey task or scene is built."""
    code = (
        "import sys, gpreps, gpreps.cli, gpreps.config, gpreps.tasks.base, gpreps.trainer, "
        "gpreps.tasks.hockey, gpreps.sim.hockey_scene, gpreps.bench.hockey; "
        "print(sorted({'pybullet', 'pytorch_kinematics'} & set(sys.modules)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize(
    "folder,extras",
    [("tests", ["test", "experiments", "hockey"]), ("experiments", ["experiments", "hockey"])],
)
def test_tests_and_experiments_imports_are_declared(folder, extras):
    allowed = _declared().union(*(_declared(e) for e in extras))
    missing = {
        dist: sorted(files)
        for dist, files in _imported_distributions(ROOT / folder).items()
        if dist not in allowed | UNDECLARED
    }
    assert not missing, (
        f"{folder}/ imports what no dependency or extra {extras} declares: {missing}"
    )


def test_every_extra_is_used_or_named_for_a_feature():
    extras = PYPROJECT["project"]["optional-dependencies"]
    assert set(extras) == {"experiments", "slurm", "ray", "hockey", "test"}
    assert "gpreps[experiments]" in extras["test"]  # the tests run the experiments' scripts
    assert "gpreps[hockey]" in extras["test"]  # and the hockey task
    assert not (_declared("hockey") | _declared("slurm") | _declared("ray")) & _declared()
    launchers = " ".join(p.read_text() for p in (ROOT / "conf" / "experiment").glob("*.yaml"))
    assert "hydra/launcher: joblib" in launchers  # hydra-joblib-launcher (experiments)


def test_every_package_ships():
    setuptools_cfg = PYPROJECT["tool"]["setuptools"]
    listed = set(setuptools_cfg["packages"])
    found = set(find_packages(where=str(ROOT), include=["gpreps", "gpreps.*"]))
    assert found <= listed, f"add {sorted(found - listed)} to [tool.setuptools] packages"
    assert listed - found == {"gpreps.conf"}, f"no such packages: {sorted(listed - found)}"
    assert setuptools_cfg["package-dir"] == {"gpreps.conf": "conf"}
    assert PYPROJECT["tool"]["setuptools"]["package-data"]["gpreps.conf"] == ["**/*.yaml"]
    others = [str(p.relative_to(ROOT)) for p in (ROOT / "conf").rglob("*") if p.is_file()]
    assert all(p.endswith(".yaml") for p in others), f"not shipped: {others}"


def test_editable_install_uses_the_top_level_conf():
    assert Path(CONF_DIR) == ROOT / "conf"


# -- the wheel, installed outside the checkout ------------------------------------------------
def _run(cmd, **kwargs) -> subprocess.CompletedProcess:
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, **kwargs)
    assert out.returncode == 0, f"{cmd}\n{out.stdout[-2000:]}\n{out.stderr[-4000:]}"
    return out


@pytest.mark.slow
def test_wheel_runs_a_cannon_job_from_another_directory(tmp_path):
    """Build the wheel offline (setuptools of this environment), install it with no
    dependencies into a fresh venv that sees this environment's site-packages through a .pth
    line (so the editable finder of the checkout is not loaded), and run gpreps-train and
    gpreps-eval from an unrelated directory."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    for name in ("gpreps", "conf"):
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    pip = [sys.executable, "-m", "pip"]
    _run(
        [
            *pip,
            "wheel",
            str(src),
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "-w",
            str(tmp_path / "dist"),
        ],
        cwd=tmp_path,
    )
    (wheel,) = (tmp_path / "dist").glob("gpreps-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for f in ("config.yaml", "task/cannon.yaml", "model/cannon.yaml", "algorithm/reps.yaml"):
        assert f"gpreps/conf/{f}" in names
    assert not [n for n in names if n.startswith(("conf/", "tests/", "experiments/"))]

    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", str(venv)])
    python = venv / ("Scripts" if os.name == "nt" else "bin") / "python"
    site = _run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"])
    deps = sysconfig.get_path("purelib")  # this environment's torch, hydra, ...
    (Path(site.stdout.strip()) / "_gpreps_test_deps.pth").write_text(deps + "\n")
    _run([*pip, "--python", str(python), "install", "--no-deps", "--no-index", str(wheel)])

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    where = _run(
        [
            str(python),
            "-c",
            "import gpreps, gpreps.config; print(gpreps.__file__, gpreps.config.CONF_DIR)",
        ],
        cwd=elsewhere,
        env=env,
    )
    module, conf = where.stdout.split()
    assert Path(module).is_relative_to(venv) and Path(conf).is_relative_to(venv), where.stdout
    assert Path(conf).name == "conf" and Path(conf).parent.name == "gpreps"

    bindir = python.parent
    run = tmp_path / "run"
    out = _run(
        [
            str(bindir / "gpreps-train"),
            "task=cannon",
            "algorithm=reps",
            "trainer.max_episodes=40",
            "logger=none",
            "trainer.progress=false",
            f"hydra.run.dir={run}",
        ],
        cwd=elsewhere,
        env=env,
    )
    assert "gpreps: after 40 real episodes" in out.stdout
    assert (run / "metrics.csv").exists() and (run / "policy.pt").exists()
    (elsewhere / "c.csv").write_text("distance,height\n5.0,1.0\n")
    out = _run(
        [str(bindir / "gpreps-eval"), str(run), "--contexts", "c.csv", "--out", "o.csv"],
        cwd=elsewhere,
        env=env,
    )
    assert "1 contexts" in out.stdout and (elsewhere / "o.csv").exists()
