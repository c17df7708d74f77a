"""TensorBoard: grouped tags, no placeholder values, the config and HParams, periodic figures."""

import csv

import pytest
from omegaconf import OmegaConf
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.hparams import api_pb2
from tensorboard.plugins.hparams import metadata as hp_metadata

from gpreps.errors import ConfigError
from gpreps.interfaces import Logger
from gpreps.learners.reps import ContextualREPS
from gpreps.loggers import NullLogger, TensorBoardLogger, flatten_config, scalar_tag
from gpreps.sources import RealEpisodes
from gpreps.tasks.cannon import CannonTask
from gpreps.trainer import Trainer

CONFIG = {
    "seed": 3,
    "trainer": {"max_episodes": 100, "progress": False, "num_threads": None},
    "task": {"_target_": "gpreps.tasks.cannon.CannonTask", "context_low": [3.0, 0.0]},
    "algorithm": {"learner": {"epsilon": 0.5, "features": "linear"}},
}


def run(run_dir, max_episodes=100, figure_every=2, config=True, source=None):
    logger = TensorBoardLogger(run_dir)
    t = Trainer(
        CannonTask(),
        ContextualREPS(),
        source if source is not None else RealEpisodes(),
        run_dir,
        max_episodes=max_episodes,
        initial_episodes=20,
        episodes_per_update=20,
        logger=logger,
        progress=False,
        figure_every=figure_every,
    )
    if config:
        cfg = {**CONFIG, "trainer": {**CONFIG["trainer"], "max_episodes": max_episodes}}
        logger.log_config(OmegaConf.to_yaml(cfg), flatten_config(cfg))
        assert logger._writer is None  # written with the first scalars, after any purge step
    return t, t.run()


def events(run_dir):
    ea = EventAccumulator(str(run_dir / "tb"), size_guidance={"images": 0, "tensors": 0})
    ea.Reload()
    return ea


def test_flatten_config_dotted_scalars_only():
    cfg = OmegaConf.create({**CONFIG, "name": "${task._target_}"})
    flat = flatten_config(cfg)
    assert flat == {
        "seed": 3,
        "trainer.max_episodes": 100,
        "trainer.progress": False,
        "task._target_": "gpreps.tasks.cannon.CannonTask",
        "task.context_low": "[3.0, 0.0]",
        "algorithm.learner.epsilon": 0.5,
        "algorithm.learner.features": "linear",
        "name": "gpreps.tasks.cannon.CannonTask",  # resolved
    }
    assert flatten_config(CONFIG)["trainer.progress"] is False


def test_scalar_tags_are_grouped():
    tags = {
        k: scalar_tag(k)
        for k in (
            "eval_error",
            "eval_fell_rate",
            "eval_cop_excess",
            "eval_disc_error",
            "kl",
            "ess",
            "dual_success",
            "dropped_samples",
            "entropy",
            "model_flight_error",
            "wall_s",
            "experience_s",
            "fit_s",
            "opt_s",
            "train_reward",
            "failed_episodes",
            "some/tag",
        )
    }
    assert tags == {
        "eval_error": "eval/error",
        "eval_fell_rate": "eval/fell_rate",
        "eval_cop_excess": "eval_detail/cop_excess",
        "eval_disc_error": "eval_detail/disc_error",
        "kl": "update/kl",
        "ess": "update/ess",
        "dual_success": "update/dual_success",
        "dropped_samples": "update/dropped_samples",
        "entropy": "update/entropy",
        "model_flight_error": "model/flight_error",
        "wall_s": "time/wall_s",
        "experience_s": "time/experience_s",
        "fit_s": "time/fit_s",
        "opt_s": "time/opt_s",
        "train_reward": "train/reward",
        "failed_episodes": "train/failed_episodes",
        "some/tag": "some/tag",
    }


def test_tensorboard_run_grouped_no_placeholders_figures_config_hparams(tmp_path):
    t, last = run(tmp_path)
    ea = events(tmp_path)
    scalars = ea.Tags()["scalars"]
    assert all("/" in tag for tag in scalars), scalars
    for tag in ("eval/error", "eval/reward", "update/kl", "time/wall_s"):
        assert tag in scalars
    assert "dropped_samples" not in scalars and "update/dropped_samples" in scalars
    # no train reward before any episode; the evaluation of the initial policy is there
    assert [e.step for e in ea.Scalars("train/reward")] == [20, 40, 60, 80, 100]
    assert [e.step for e in ea.Scalars("eval/error")] == [0, 20, 40, 60, 80, 100]
    # the policy's figure: the initial one, every 2nd update, the final one (5 updates)
    assert [e.step for e in ea.Images("policy")] == [0, 40, 80, 100]
    assert [e.step for e in ea.Images("final_policy")] == [100]
    # the config as text, its indentation kept (a Markdown code block)
    text = ea.Tensors("config/text_summary")[0].tensor_proto.string_val[0].decode()
    assert "    trainer:\n      max_episodes: 100" in text
    # the HParams plugin's records sit in this run's own event file
    content = ea.PluginTagToContent(hp_metadata.PLUGIN_NAME)
    start = hp_metadata.parse_session_start_info_plugin_data(
        content[hp_metadata.SESSION_START_INFO_TAG]
    )
    assert start.hparams["algorithm.learner.epsilon"].number_value == 0.5
    assert start.hparams["algorithm.learner.features"].string_value == "linear"
    exp = hp_metadata.parse_experiment_plugin_data(content[hp_metadata.EXPERIMENT_TAG])
    assert "eval/error" in [m.name.tag for m in exp.metric_infos]
    end = hp_metadata.parse_session_end_info_plugin_data(content[hp_metadata.SESSION_END_INFO_TAG])
    assert end.status == api_pb2.STATUS_SUCCESS
    assert not [p for p in (tmp_path / "tb").iterdir() if p.is_dir()]  # no sub-run
    # metrics.csv keeps its names and columns; row 0's train reward is an empty cell
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    header = list(rows[0])
    assert header[:5] == ["update", "episode", "experience_s", "train_reward", "failed_episodes"]
    assert "eval_error" in header and "kl" in header and "eval/error" not in header
    assert rows[0]["train_reward"] == "" and float(rows[1]["train_reward"]) < 0
    assert "train_reward" not in t.metrics[0]


def test_the_hparams_table_shows_the_final_metric_values(tmp_path):
    """What TensorBoard's HParams dashboard lists: one session, the last eval values."""
    from tensorboard import context
    from tensorboard.backend.event_processing import data_provider, plugin_event_multiplexer
    from tensorboard.plugins import base_plugin
    from tensorboard.plugins.hparams import backend_context, list_session_groups

    _, last = run(tmp_path, max_episodes=40, figure_every=0)
    logdir = str(tmp_path / "tb")
    mux = plugin_event_multiplexer.EventMultiplexer()
    mux.AddRunsFromDirectory(logdir)
    mux.Reload()
    provider = data_provider.MultiplexerDataProvider(mux, logdir)
    ctx = base_plugin.TBContext(logdir=logdir, multiplexer=mux, data_provider=provider)
    request = api_pb2.ListSessionGroupsRequest(
        allowed_statuses=[api_pb2.STATUS_SUCCESS], start_index=0, slice_size=10
    )
    groups = list_session_groups.Handler(
        context.RequestContext(), backend_context.Context(ctx), "", request
    ).run()
    assert len(groups.session_groups) == 1
    values = {m.name.tag: m for m in groups.session_groups[0].metric_values}
    assert values["eval/error"].training_step == 40
    assert values["eval/error"].value == pytest.approx(last["eval_error"], rel=1e-6)


def test_a_resumed_run_logs_its_config_at_the_resumed_step(tmp_path):
    run(tmp_path, max_episodes=40, figure_every=0)
    run(tmp_path, max_episodes=80, figure_every=0)
    ea = events(tmp_path)
    assert [e.step for e in ea.Tensors("config/text_summary")] == [0, 40]
    steps = [e.step for e in ea.Scalars("eval/error")]
    assert steps == [0, 20, 40, 60, 80]  # no duplicates


def test_a_failed_run_ends_with_status_failure(tmp_path):
    class Broken(RealEpisodes):
        def draw(self, episodes, policy, task, generator):
            if len(episodes) > 20:
                raise RuntimeError("broken source")
            return super().draw(episodes, policy, task, generator)

    with pytest.raises(RuntimeError, match="broken source"):
        run(tmp_path, max_episodes=60, source=Broken())
    content = events(tmp_path).PluginTagToContent(hp_metadata.PLUGIN_NAME)
    end = hp_metadata.parse_session_end_info_plugin_data(content[hp_metadata.SESSION_END_INFO_TAG])
    assert end.status == api_pb2.STATUS_FAILURE


def test_figure_every_zero_logs_only_the_final_figure(tmp_path):
    run(tmp_path, max_episodes=60, figure_every=0, config=False)
    ea = events(tmp_path)
    assert ea.Tags()["images"] == ["final_policy"]
    assert (tmp_path / "final.png").stat().st_size > 0


def test_the_null_logger_takes_everything_and_writes_nothing(tmp_path, monkeypatch):
    """logger=none: every Logger method is there (the Trainer calls them unconditionally) and
    none of them writes a file."""
    import matplotlib.pyplot as plt

    from gpreps.interfaces import Logger

    monkeypatch.chdir(tmp_path)
    logger = NullLogger()
    assert isinstance(logger, Logger)
    logger.log_config("a: 1\n", {"a": 1}, ["eval_error"])
    logger.log_scalars(3, {"eval_error": 1.0})
    fig = plt.figure()
    logger.log_figure(3, "policy", fig)
    plt.close(fig)
    logger.end_run(True)
    logger.close()
    assert list(tmp_path.iterdir()) == []


def test_the_cannon_figure_draws_the_paths_and_marks_the_targets():
    import matplotlib.pyplot as plt

    task = CannonTask()
    fig = task.figure(task.initial_policy())
    try:
        ax = fig.axes[0]
        lines = ax.get_lines()
        targets = [
            (float(line.get_xdata()[0]), float(line.get_ydata()[0]))
            for line in lines
            if line.get_marker() == "x"
        ]
        grid = task.eval_contexts()
        assert len(targets) == 5
        assert targets[0] == (float(grid[0, 0]), float(grid[0, 1]))
        assert targets[-1] == (float(grid[-1, 0]), float(grid[-1, 1]))
        paths = [line for line in lines if line.get_marker() == "." and len(line.get_xdata()) > 2]
        assert len(paths) == 5
        assert min(float(p.get_ydata()[-1]) for p in paths) <= 0.0  # drawn until they land
        assert "error" in ax.get_title()
    finally:
        plt.close(fig)
    assert fig.number not in plt.get_fignums()


def test_figures_are_closed_after_logging(tmp_path):
    import matplotlib.pyplot as plt

    before = set(plt.get_fignums())
    run(tmp_path, max_episodes=60, figure_every=1, config=False)
    assert set(plt.get_fignums()) <= before


# -- the Logger protocol -----------------------------------------------------------------------
class RecordingLogger(Logger):
    """Defines only what a logger must; the hooks are the protocol's no-op defaults."""

    def __init__(self):
        self.steps = []

    def log_scalars(self, step, scalars):
        self.steps.append(step)

    def log_figure(self, step, tag, figure):
        pass


def test_a_logger_subclassing_the_protocol_gets_no_op_hooks(tmp_path):
    logger = RecordingLogger()
    assert isinstance(logger, Logger)
    assert logger.set_purge_step(3) is None
    assert logger.log_config("a: 1\n", {"a": 1}) is None
    assert logger.end_run(False) is None
    assert logger.close() is None
    with pytest.raises(TypeError, match="log_figure"):  # what a logger is for is not optional

        class NoFigures(Logger):
            def log_scalars(self, step, scalars):
                pass

        NoFigures()
    Trainer(
        CannonTask(),
        ContextualREPS(),
        RealEpisodes(),
        tmp_path,
        max_episodes=40,
        initial_episodes=20,
        episodes_per_update=20,
        logger=logger,
        progress=False,
        figure_every=0,
    ).run()
    assert logger.steps == [0, 20, 40]


def test_the_trainer_ends_the_run_on_the_logger(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(
        RecordingLogger, "end_run", lambda self, success=True: calls.append(success)
    )
    monkeypatch.setattr(RecordingLogger, "close", lambda self: calls.append("close"))
    args = dict(max_episodes=40, initial_episodes=20, episodes_per_update=20, progress=False)
    t = Trainer(
        CannonTask(),
        ContextualREPS(),
        RealEpisodes(),
        tmp_path / "a",
        **args,
        logger=RecordingLogger(),
    )
    t.run()
    assert calls == [True, "close"]
    calls.clear()
    t = Trainer(
        CannonTask(),
        ContextualREPS(),
        RealEpisodes(),
        tmp_path / "b",
        **args,
        logger=RecordingLogger(),
    )
    monkeypatch.setattr(t, "update", lambda episodes: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        t.run()
    assert calls == [False, "close"]


def test_a_duck_typed_logger_without_the_hooks_is_refused_before_the_run(tmp_path):
    class Partial:  # the protocol's methods before log_config and end_run were part of it
        def log_scalars(self, step, scalars): ...

        def log_figure(self, step, tag, figure): ...

        def set_purge_step(self, step): ...

        def close(self): ...

    with pytest.raises(ConfigError, match=r"Partial lacks \['log_config', 'end_run'\]"):
        Trainer(
            CannonTask(),
            ContextualREPS(),
            RealEpisodes(),
            tmp_path / "run",
            logger=Partial(),
            progress=False,
        )
    assert not (tmp_path / "run").exists()
