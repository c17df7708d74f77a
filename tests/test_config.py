"""Every option of every config group composes and instantiates; the model group is optional."""

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import MissingConfigException
from hydra.utils import instantiate
from omegaconf import OmegaConf

from gpreps.cli import CONF_DIR, build_trainer
from gpreps.errors import ConfigError

CONF = Path(CONF_DIR)


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


def compose_cfg(overrides: list[str], **kwargs):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose(config_name="config", overrides=overrides, **kwargs)


@pytest.mark.parametrize("task", options("task"))
def test_every_task_instantiates(task):
    cfg = compose_cfg([f"task={task}"])
    t = instantiate(cfg.task)
    assert list(cfg.task.get("context_names", [])) == t.context_names  # the pendulum has none
    assert t.initial_policy().omega_dim == t.omega_dim


@pytest.mark.parametrize("algorithm", options("algorithm"))
def test_every_algorithm_builds_a_trainer(algorithm, tmp_path):
    task = "pendulum" if algorithm == "pilco" else "cannon"  # PILCO is single-context
    cfg = compose_cfg([f"algorithm={algorithm}", f"task={task}", "logger=none"])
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
    with pytest.raises(MissingConfigException, match="nosuchtask"):
        compose_cfg(["task=nosuchtask"])


# -- the optional model group ----------------------------------------------------------------
@pytest.mark.parametrize("task", ["cannon", "throwing"])
@pytest.mark.parametrize("algorithm", ["gpreps", "gpreps_ccmaes"])
def test_gpreps_picks_the_model_named_after_the_task(task, algorithm):
    cfg = compose_cfg([f"task={task}", f"algorithm={algorithm}"])
    assert OmegaConf.to_container(cfg.model) == OmegaConf.to_container(
        OmegaConf.load(CONF / "model" / f"{task}.yaml")
    )
    assert cfg.algorithm.source.graph == cfg.model


@pytest.fixture
def no_model_task(tmp_path):
    """A user's config folder with a task that has no conf/model/<task>.yaml."""
    (tmp_path / "task").mkdir()
    (tmp_path / "task" / "free.yaml").write_text((CONF / "task" / "cannon.yaml").read_text())
    return f"hydra.searchpath=[file://{tmp_path}]"


def test_model_free_algorithm_runs_a_task_without_model_yaml(no_model_task, tmp_path):
    cfg = compose_cfg([no_model_task, "task=free", "algorithm=reps", "logger=none"])
    assert "model" not in cfg
    trainer = build_trainer(cfg, tmp_path / "run")
    assert trainer.task.context_names == ["distance", "height"]


@pytest.mark.parametrize(
    "overrides,message",
    [
        (
            ["task=free", "algorithm=gpreps"],
            "algorithm=gpreps samples from a forward model, but "
            "conf/model/free.yaml is not on the config search path",
        ),
        (["task=free", "algorithm=gpreps_ccmaes", "model=nosuch"], "conf/model/nosuch.yaml"),
        (["task=cannon", "algorithm=gpreps", "~model"], "model=null removed it"),
        (["task=cannon", "algorithm=reps", "model=nosuch"], "model=nosuch: conf/model/nosuch"),
    ],
)
def test_a_missing_model_is_a_one_line_config_error(no_model_task, tmp_path, overrides, message):
    cfg = compose_cfg([no_model_task, *overrides, "logger=none"], return_hydra_config=True)
    with pytest.raises(ConfigError, match=message) as e:
        build_trainer(cfg, tmp_path / "run")
    assert "\n" not in str(e.value)
    assert not (tmp_path / "run").exists()  # named before anything is written


def test_model_free_algorithm_ignores_a_removed_model(tmp_path):
    cfg = compose_cfg(["task=cannon", "algorithm=reps", "~model", "logger=none"])
    assert "model" not in cfg
    build_trainer(cfg, tmp_path)
