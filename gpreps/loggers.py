"""Loggers (the :class:`gpreps.interfaces.Logger` protocol, which both subclass): TensorBoard
and a no-op. Every artefact goes under the run dir.

TensorBoard tags are grouped by :func:`scalar_tag` (``eval/error``, ``eval/limits_rate``,
``eval_detail/cop_excess``, ``update/kl``, ``model/flight_error``, ``time/wall_s``,
``train/reward``), the group's name said once, so the dashboard opens on the headline
evaluation curves (error, reward, the task's flag rates); ``metrics.csv`` keeps the plain names.
:meth:`TensorBoardLogger.log_config` writes the composed config as text and the run's
hyper-parameters to TensorBoard's HParams plugin (e.g. from :func:`flatten_config`), and
:meth:`TensorBoardLogger.end_run` the run's status for that table.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from gpreps.interfaces import Logger

__all__ = [
    "HPARAM_METRICS",
    "Logger",
    "NullLogger",
    "TensorBoardLogger",
    "flatten",
    "flatten_config",
    "scalar_group",
    "scalar_tag",
]

Scalar = float | int | str | bool

#: what the Trainer logs under ``train/`` (the rest: see :func:`scalar_group`)
TRAIN_KEYS = frozenset({"train_reward", "failed_episodes", "episode", "update"})

#: the metrics of the HParams table by default (metrics.csv names; their last logged values)
HPARAM_METRICS = ("eval_reward", "eval_error", "eval_error_max", "train_reward")


#: the headline evaluation numbers (``eval/``; the task's flag rates, ``eval_*_rate``, too)
EVAL_HEADLINE = frozenset({"eval_reward", "eval_error", "eval_error_max"})


def scalar_group(key: str) -> str:
    """The TensorBoard group of a metrics.csv column: ``eval`` (the headline: eval reward,
    error, max error and the task's flag rates ``eval_*_rate``), ``eval_detail`` (the task's
    further metrics and the named evaluation sets' errors), ``model`` (``model_*``: the forward
    models' quality), ``time`` (``*_s``: seconds), ``train`` (the real episodes:
    :data:`TRAIN_KEYS`), else ``update`` (the learner's and the sample source's numbers: kl,
    eta, ess, entropy, samples, dropped_*, ...)."""
    if key in EVAL_HEADLINE or (key.startswith("eval_") and key.endswith("_rate")):
        return "eval"
    if key.startswith("eval_"):
        return "eval_detail"
    if key.startswith("model_"):
        return "model"
    if key.endswith("_s"):
        return "time"
    if key in TRAIN_KEYS:
        return "train"
    return "update"


def scalar_tag(key: str) -> str:
    """``<group>/<name>`` (:func:`scalar_group`), the name without the key's own ``eval_``,
    ``model_`` or ``train_`` prefix (``eval_error`` -> ``eval/error``, ``model_flight_error``
    -> ``model/flight_error``); a key that already holds a ``/`` is kept."""
    if "/" in key:
        return key
    group = scalar_group(key)
    name = key
    for prefix in ("eval_", "model_", "train_"):
        if key.startswith(prefix) and len(key) > len(prefix):
            name = key[len(prefix) :]
            break
    return f"{group}/{name}"


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mappings to ``{"a.b.c": value}``: lists, scalars and empty mappings are values
    (as they are; the resume guard compares these)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping) and v:
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def flatten_config(cfg: Mapping[str, Any], prefix: str = "") -> dict[str, Scalar]:
    """Nested mappings flattened to dotted keys (``algorithm.learner.epsilon``), scalars only:
    bool, int, float and str are kept, lists (and anything else) become their ``str``, None
    values (and empty mappings) are left out (TensorBoard's HParams plugin has no null). An
    OmegaConf config is resolved first."""
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(cfg, DictConfig):
            cfg = OmegaConf.to_container(cfg, resolve=True)
    except ImportError:  # pragma: no cover - omegaconf comes with hydra
        pass
    out: dict[str, Scalar] = {}
    for key, v in flatten(cfg, prefix).items():
        if v is None or isinstance(v, Mapping):
            continue
        if isinstance(v, (bool, int, float, str)):
            out[key] = v
        elif isinstance(v, (list, tuple)):
            out[key] = str(list(v))
        else:
            out[key] = str(v)
    return out


class NullLogger(Logger):
    """Logs nothing (the protocol's hooks are its no-op defaults)."""

    def __init__(self, run_dir: str | Path | None = None) -> None:
        pass

    def log_scalars(self, step: int, scalars: dict[str, float]) -> None:
        pass

    def log_figure(self, step: int, tag: str, figure) -> None:
        pass


class TensorBoardLogger(Logger):
    """TensorBoard event files in ``<run_dir>/<subdir>``; x-axis = real episodes so far.

    Scalars are tagged ``prefix + scalar_tag(key)`` (grouped, see :func:`scalar_group`).
    ``purge_step`` (set by the Trainer on resume) drops events a killed run logged after its
    last checkpoint, so a resumed curve has no duplicate points.
    """

    def __init__(self, run_dir: str | Path = ".", subdir: str = "tb", prefix: str = "") -> None:
        self.log_dir = Path(run_dir) / subdir
        self.prefix = prefix
        self._writer = None
        self._purge_step: int | None = None
        self._pending_config: tuple[str, dict[str, Scalar], list[str]] | None = None
        self._hparams_written = False

    def set_purge_step(self, step: int | None) -> None:
        self._purge_step = step

    @property
    def writer(self):
        if self._writer is None:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(str(self.log_dir), purge_step=self._purge_step)
        return self._writer

    def log_scalars(self, step: int, scalars: dict[str, float]) -> None:
        self._write_config()
        for k, v in scalars.items():
            self.writer.add_scalar(self.prefix + scalar_tag(k), float(v), global_step=int(step))
        self.writer.flush()

    def log_figure(self, step: int, tag: str, figure) -> None:
        """Log a matplotlib figure (not closed here: the caller closes it)."""
        self._write_config()
        self.writer.add_figure(self.prefix + tag, figure, global_step=int(step), close=False)
        self.writer.flush()

    def log_config(
        self,
        config_yaml: str,
        hparams: Mapping[str, Scalar],
        metrics: Iterable[str] | None = None,
    ) -> None:
        """The composed config (text tag ``config``) and the run's hyper-parameters
        (HParams plugin), in this run's own event file (not a sub-run as
        ``SummaryWriter.add_hparams`` makes).

        Args:
            config_yaml: the composed config, e.g. ``OmegaConf.to_yaml(cfg)``.
            hparams: name -> bool/int/float/str (e.g. :func:`flatten_config` of the config);
                other values are made scalars as :func:`flatten_config` does (None left out).
            metrics: the HParams table's metric columns, as metrics.csv names (a dict's keys;
                default :data:`HPARAM_METRICS`). The table shows each one's last logged
                value, so it holds the final values at the end of the run, no placeholders.

        Written with the first scalars or figure (after the Trainer has set the purge step
        of a resumed run), at step 0, or at the resumed step on a resume.
        """
        hp = flatten_config({str(k): v for k, v in hparams.items()})
        names = list(metrics) if metrics is not None else list(HPARAM_METRICS)
        self._pending_config = (str(config_yaml), hp, names)

    def _write_config(self) -> None:
        if self._pending_config is None:
            return
        from torch.utils.tensorboard.summary import hparams as hparams_summary

        config_yaml, hp, names = self._pending_config
        self._pending_config = None
        step = 0 if self._purge_step is None else max(int(self._purge_step) - 1, 0)
        # indented: a Markdown code block, so the YAML's indentation survives
        text = "\n".join("    " + line for line in config_yaml.splitlines())
        self.writer.add_text(self.prefix + "config", text, global_step=step)
        metric_tags = {self.prefix + scalar_tag(m): 0.0 for m in names}
        exp, ssi, _ = hparams_summary(hp, metric_tags)
        self.writer.file_writer.add_summary(exp, step)
        self.writer.file_writer.add_summary(ssi, step)
        self._hparams_written = True
        self.writer.flush()

    def end_run(self, success: bool = True) -> None:
        """The run's end for the HParams table (status success or failure); only after
        :meth:`log_config`."""
        self._write_config()
        if not self._hparams_written:
            return
        from tensorboard.compat.proto.summary_pb2 import Summary, SummaryMetadata
        from tensorboard.plugins.hparams.api_pb2 import Status
        from tensorboard.plugins.hparams.metadata import (
            PLUGIN_DATA_VERSION,
            PLUGIN_NAME,
            SESSION_END_INFO_TAG,
        )
        from tensorboard.plugins.hparams.plugin_data_pb2 import HParamsPluginData, SessionEndInfo

        status = Status.Value("STATUS_SUCCESS" if success else "STATUS_FAILURE")
        content = HParamsPluginData(
            session_end_info=SessionEndInfo(status=status), version=PLUGIN_DATA_VERSION
        )
        meta = SummaryMetadata(
            plugin_data=SummaryMetadata.PluginData(
                plugin_name=PLUGIN_NAME, content=content.SerializeToString()
            )
        )
        sei = Summary(value=[Summary.Value(tag=SESSION_END_INFO_TAG, metadata=meta)])
        self.writer.file_writer.add_summary(sei)
        self.writer.flush()

    def close(self) -> None:
        self._write_config()
        if self._writer is not None:
            self._writer.close()
