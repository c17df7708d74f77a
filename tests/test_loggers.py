"""TensorBoard: grouped tags, no placeholder values, the config and HParams, periodic figures."""

import csv

import pytest
from omegaconf import OmegaConf
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.hparams import api_pb2
from tensorboard.plugins.hparams import metadata as hp_metadata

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
        "eval_error": "eval/eval_error",
        "eval_fell_rate": "eval/eval_fell_rate",
        "kl": "update/kl",
        "ess": "update/ess",
        "dual_success": "update/dual_success",
        "dropped_samples": "update/dropped_samples",
        "entropy": "update/entropy",
        "model_flight_error": "model/model_flight_error",
        "wall_s": "time/wall_s",
        "experience_s": "time/experience_s",
        "fit_s": "time/fit_s",
        "opt_s": "time/opt_s",
        "train_reward": "train/train_reward",
        "failed_episodes": "train/failed_episodes",
        "some/tag": "some/tag",
    }


def test_tensorboard_run_grouped_no_placeholders_figures_config_hparams(tmp_path):
    t, last = run(tmp_path)
    ea = events(tmp_path)
    scalars = ea.Tags()["scalars"]
    assert all("/" in tag for tag in scalars), scalars
    for tag in ("eval/eval_error", "eval/eval_reward", "update/kl", "time/wall_s"):
        assert tag in scalars
    assert "dropped_samples" not in scalars and "update/dropped_samples" in scalars
    # no train reward before any episode; the evaluation of the initial policy is there
    assert [e.step for e in ea.Scalars("train/train_reward")] == [20, 40, 60, 80, 100]
    assert [e.step for e in ea.Scalars("eval/eval_error")] == [0, 20, 40, 60, 80, 100]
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
    assert "eval/eval_error" in [m.name.tag for m in exp.metric_infos]
    end = hp_metadata.parse_session_end_info_plugin_data(content[hp_metadata.SESSION_END_INFO_TAG])
    assert end.status == api_pb2.STATUS_SUCCESS
    assert not [p for p in (tmp_path / "tb").iterdir() if p.is_dir()]  # no sub-run
    # metrics.csv keeps its names and columns; row 0's train reward is an empty cell
    rows = list(csv.DictReader(open(tmp_path / "metrics.csv")))
    header = list(rows[0])
    assert header[:5] == ["update", "episode", "experience_s", "train_reward", "failed_episodes"]
    assert "eval_error" in header and "kl" in header and "eval/eval_error" not in header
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
    assert values["eval/eval_error"].training_step == 40
    assert values["eval/eval_error"].value == pytest.approx(last["eval_error"], rel=1e-6)


def test_a_resumed_run_logs_its_config_at_the_resumed_step(tmp_path):
    run(tmp_path, max_episodes=40, figure_every=0)
    run(tmp_path, max_episodes=80, figure_every=0)
    ea = events(tmp_path)
    assert [e.step for e in ea.Tensors("config/text_summary")] == [0, 40]
    steps = [e.step for e in ea.Scalars("eval/eval_error")]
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


def test_the_null_logger_takes_the_config():
    logger = NullLogger()
    logger.log_config("a: 1\n", {"a": 1}, ["eval_error"])
    logger.end_run(True)
    logger.close()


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
