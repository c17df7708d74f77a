"""Every option of every config group composes and instantiates."""

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from gpreps.cli import build_trainer

CONF = Path(__file__).resolve().parents[1] / "conf"


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


def compose_cfg(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="config", overrides=overrides)


@pytest.mark.parametrize("task", options("task"))
def test_every_task_instantiates(task):
    cfg = compose_cfg([f"task={task}"])
    t = instantiate(cfg.task)
    assert list(cfg.task.context_names) == t.context_names
    assert t.initial_policy().omega_dim == t.omega_dim


@pytest.mark.parametrize("algorithm", options("algorithm"))
def test_every_algorithm_builds_a_trainer(algorithm, tmp_path):
    cfg = compose_cfg([f"algorithm={algorithm}", "logger=none"])
    trainer = build_trainer(cfg, tmp_path)
    assert trainer.policy.omega_dim == trainer.task.omega_dim


@pytest.mark.parametrize("logger", options("logger"))
def test_every_logger_instantiates(logger, tmp_path):
    cfg = compose_cfg([f"logger={logger}"])
    instantiate(cfg.logger, run_dir=str(tmp_path)).close()


@pytest.mark.parametrize("experiment", options("experiment"))
def test_every_experiment_composes(experiment, tmp_path):
    cfg = compose_cfg([f"experiment={experiment}", "logger=none"])
    build_trainer(cfg, tmp_path)


def test_unknown_group_option_is_named():
    with pytest.raises(Exception, match="nosuchtask"):
        compose_cfg(["task=nosuchtask"])
