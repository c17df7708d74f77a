"""The tests of the scripts in experiments/: :func:`experiment` loads one as a module,
:func:`stopped_run` makes a short gpreps-train run for a script to open."""

import importlib.util
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[2]


def experiment(name: str) -> ModuleType:
    """``experiments/<name>.py`` imported as a module (the folder is not a package)."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def stopped_run(run: Path, overrides: list[str]) -> Path:
    """A run directory as gpreps-train leaves it (episodes, checkpoint, ``.hydra/config.yaml``)
    after the short run ``overrides`` compose (logger and progress off)."""
    from omegaconf import OmegaConf

    from gpreps.config import build_trainer
    from tests.helpers import compose_config

    cfg = compose_config([*overrides, "logger=none", "trainer.progress=false"])
    build_trainer(cfg, run).run()
    (run / ".hydra").mkdir()
    OmegaConf.save(cfg, run / ".hydra" / "config.yaml")
    return run


def snapshot(run: Path) -> list:
    """Every file under ``run`` with its modification time: equal before and after means
    nothing was written."""
    return sorted((p.relative_to(run), p.stat().st_mtime_ns) for p in run.rglob("*"))
