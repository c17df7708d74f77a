"""Every option of every config group composes and instantiates; the model group is optional;
the composition root's checks (gpreps.config) name the keys the user sets."""

import re

import pytest
from hydra.errors import MissingConfigException
from hydra.utils import instantiate
from omegaconf import OmegaConf

from gpreps.config import build_component, build_trainer
from gpreps.errors import ConfigError
from tests.helpers import CONF, compose_config


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


@pytest.mark.parametrize("task", options("task"))
def test_every_task_instantiates(task):
    cfg = compose_config([f"task={task}"])
    t = instantiate(cfg.task)
    assert list(cfg.task.get("context_names", [])) == t.context_names  # the pendulum has none
    assert t.initial_policy().omega_dim == t.omega_dim


@pytest.mark.parametrize("algorithm", options("algorithm"))
def test_every_algorithm_builds_a_trainer(algorithm, tmp_path):
    task = "pendulum" if algorithm == "pilco" else "cannon"  # PILCO is single-context
    cfg = compose_config([f"algorithm={algorithm}", f"task={task}", "logger=none"])
    trainer = build_trainer(cfg, tmp_path)
    assert trainer.policy.omega_dim == trainer.task.omega_dim


@pytest.mark.parametrize("logger", options("logger"))
def test_every_logger_instantiates(logger, tmp_path):
    cfg = compose_config([f"logger={logger}"])
    instantiate(cfg.logger, run_dir=str(tmp_path)).close()


@pytest.mark.parametrize("experiment", options("experiment"))
def test_every_experiment_composes(experiment, tmp_path):
    cfg = compose_config([f"experiment={experiment}", "logger=none"])
    build_trainer(cfg, tmp_path)


def test_per_context_value_needs_several_omegas_per_context(tmp_path):
    base = [
        "task=cannon",
        "algorithm=gpreps",
        "logger=none",
        "algorithm.learner.features=per_context",
    ]
    with pytest.raises(ConfigError, match=r"features=per_context.*omegas_per_context >= 2"):
        build_trainer(compose_config(base), tmp_path / "one")
    cfg = compose_config([*base, "algorithm.source.omegas_per_context=5"])
    assert build_trainer(cfg, tmp_path / "five").source.omegas_per_context == 5
    assert not (tmp_path / "one").exists()  # refused before the store was opened


@pytest.mark.parametrize(
    "algorithm",
    ["reps", "reps_extra_context", "gpreps", "gp_direct", "gpreps_reward_decomposition"],
)
def test_rbf_centres_is_a_plain_override(algorithm, tmp_path):
    """Every REPS-family YAML carries rbf_centres (no `+` needed): 3 per dim on the cannon's
    2-D contexts is 3 x 3 = 9 value features, the YAML's 5 is 25."""
    base = [
        "task=cannon",
        f"algorithm={algorithm}",
        "logger=none",
        "algorithm.learner.features=rbf",
    ]
    five = build_trainer(compose_config(base), tmp_path / "five")
    three = build_trainer(
        compose_config([*base, "algorithm.learner.rbf_centres=3"]), tmp_path / "3"
    )
    assert five.learner.features.num_features(2) == 25
    assert three.learner.features.num_features(2) == 9


def test_unknown_group_option_is_named():
    with pytest.raises(MissingConfigException, match="nosuchtask"):
        compose_config(["task=nosuchtask"])


# -- the optional model group ----------------------------------------------------------------
@pytest.mark.parametrize("task", ["cannon", "throwing"])
@pytest.mark.parametrize("algorithm", ["gpreps", "gpreps_ccmaes"])
def test_gpreps_picks_the_model_named_after_the_task(task, algorithm):
    cfg = compose_config([f"task={task}", f"algorithm={algorithm}"])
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
    cfg = compose_config([no_model_task, "task=free", "algorithm=reps", "logger=none"])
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
    cfg = compose_config([no_model_task, *overrides, "logger=none"], return_hydra_config=True)
    with pytest.raises(ConfigError, match=message) as e:
        build_trainer(cfg, tmp_path / "run")
    assert "\n" not in str(e.value)
    assert not (tmp_path / "run").exists()  # named before anything is written


def test_model_free_algorithm_ignores_a_removed_model(tmp_path):
    cfg = compose_config(["task=cannon", "algorithm=reps", "~model", "logger=none"])
    assert "model" not in cfg
    build_trainer(cfg, tmp_path)


@pytest.mark.parametrize(
    "target,message",
    [
        ("no_such_module.Task", "No module named 'no_such_module' (is its module installed"),
        ("gpreps.tasks.cannon.Nope", "module 'gpreps.tasks.cannon' ("),
    ],
)
def test_a_target_that_cannot_be_imported_is_one_line(target, message):
    with pytest.raises(ConfigError, match=r"task\._target_=") as e:
        build_component(OmegaConf.create({"_target_": target}), "task")
    assert message in str(e.value)
    assert "\n" not in str(e.value)


# -- the schedule: checked once, named by the key the user sets ------------------------------
@pytest.mark.parametrize(
    "override,message",
    [
        ("algorithm.initial_episodes=0", "algorithm.initial_episodes=0 is out of range"),
        ("algorithm.episodes_per_update=1.5", "algorithm.episodes_per_update=1.5 must be an"),
        ("trainer.eval_every=0", "trainer.eval_every=0 is out of range"),
        ("trainer.figure_every=-1", "trainer.figure_every=-1 is out of range"),
        ("trainer.progress_every_s=0", "trainer.progress_every_s=0 is out of range"),
        (
            "algorithm.max_episodes=5",
            "algorithm.initial_episodes=20 exceeds the budget algorithm.max_episodes=5",
        ),
        (
            "trainer.max_episodes=5",
            "algorithm.initial_episodes=20 exceeds the budget trainer.max_episodes=5",
        ),
    ],
)
def test_schedule_errors_name_the_config_key(tmp_path, override, message):
    cfg = compose_config(["algorithm=reps", "logger=none", override])
    with pytest.raises(ConfigError, match="^" + re.escape(message)):
        build_trainer(cfg, tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_the_trainer_names_its_own_arguments(tmp_path):
    """Used from Python, the same checks name the Trainer's arguments (no config key)."""
    from gpreps.learners.reps import ContextualREPS
    from gpreps.sources import RealEpisodes
    from gpreps.tasks.cannon import CannonTask
    from gpreps.trainer import Trainer

    def make(**kw):
        return Trainer(CannonTask(), ContextualREPS(), RealEpisodes(), tmp_path / "run", **kw)

    with pytest.raises(ConfigError, match="^initial_episodes=0 is out of range"):
        make(initial_episodes=0)
    with pytest.raises(
        ConfigError, match="^initial_episodes=30 exceeds the budget max_episodes=20"
    ):
        make(initial_episodes=30, max_episodes=20)
    with pytest.raises(ConfigError, match="^eval_every=2.0 must be an integer"):
        make(eval_every=2.0)
    assert not (tmp_path / "run").exists()


# -- run directories written before a class moved ---------------------------------------------
OLD_PILCO_SOURCE = ["task=pendulum", "algorithm=pilco", "logger=none"]


def test_a_run_config_naming_the_old_pilco_source_builds_and_resumes(tmp_path):
    """Runs started before PilcoDynamics moved to gpreps.sources.pilco name
    gpreps.learners.pilco.PilcoDynamics in .hydra/config.yaml: it still instantiates the same
    class, and the resume guard reads it as the new path."""
    from gpreps.config import guard_resume, run_config_path
    from gpreps.sources.pilco import PilcoDynamics

    old = compose_config(
        [*OLD_PILCO_SOURCE, "algorithm.source._target_=gpreps.learners.pilco.PilcoDynamics"]
    )
    assert type(build_trainer(old, tmp_path / "old").source) is PilcoDynamics
    new = compose_config(OLD_PILCO_SOURCE)
    assert new.algorithm.source._target_ == "gpreps.sources.pilco.PilcoDynamics"
    run_dir = tmp_path / "resumed"
    run_config_path(run_dir).parent.mkdir(parents=True)
    run_config_path(run_dir).write_text(OmegaConf.to_yaml(old))
    assert guard_resume(new, run_dir) == {}
    other = compose_config([*OLD_PILCO_SOURCE, "algorithm.source.max_points=50"])
    with pytest.raises(ConfigError, match="algorithm.source.max_points"):
        guard_resume(other, run_dir)  # the guard still compares everything else


def test_a_run_config_written_before_a_setting_was_added_resumes_at_its_default(tmp_path):
    """A run started before ``algorithm.source.omegas_per_context`` was in the YAML resumes
    with today's config, whose value is the class's default (the run had it without the key);
    any other value is refused."""
    from gpreps.config import guard_resume, run_config_path

    base = ["task=cannon", "algorithm=gpreps", "logger=none"]
    old = OmegaConf.create(OmegaConf.to_container(compose_config(base)))
    del old.algorithm.source["omegas_per_context"]
    run_dir = tmp_path / "run"
    run_config_path(run_dir).parent.mkdir(parents=True)
    run_config_path(run_dir).write_text(OmegaConf.to_yaml(old))
    assert guard_resume(compose_config(base), run_dir) == {}
    changed = compose_config([*base, "algorithm.source.omegas_per_context=5"])
    with pytest.raises(ConfigError, match=r"omegas_per_context \(None -> 5\)"):
        guard_resume(changed, run_dir)
    other = compose_config([*base, "algorithm.source.num_trajectories=3"])
    del old.algorithm.source["num_trajectories"]  # a missing key whose value is not the default
    run_config_path(run_dir).write_text(OmegaConf.to_yaml(old))
    with pytest.raises(ConfigError, match="num_trajectories"):
        guard_resume(other, run_dir)
