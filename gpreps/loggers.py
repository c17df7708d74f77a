"""Loggers (the :class:`gpreps.interfaces.Logger` protocol): TensorBoard and a no-op. Every
artefact goes under the run dir."""

from __future__ import annotations

from pathlib import Path

from gpreps.interfaces import Logger

__all__ = ["Logger", "NullLogger", "TensorBoardLogger"]


class NullLogger:
    """Logs nothing."""

    def __init__(self, run_dir: str | Path | None = None) -> None:
        pass

    def log_scalars(self, step: int, scalars: dict[str, float]) -> None:
        pass

    def log_figure(self, step: int, tag: str, figure) -> None:
        pass

    def set_purge_step(self, step: int | None) -> None:
        pass

    def close(self) -> None:
        pass


class TensorBoardLogger:
    """TensorBoard event files in ``<run_dir>/<subdir>``; x-axis = real episodes so far.

    ``purge_step`` (set by the Trainer on resume) drops events a killed run logged after its
    last checkpoint, so a resumed curve has no duplicate points.
    """

    def __init__(self, run_dir: str | Path = ".", subdir: str = "tb", prefix: str = "") -> None:
        self.log_dir = Path(run_dir) / subdir
        self.prefix = prefix
        self._writer = None
        self._purge_step: int | None = None

    def set_purge_step(self, step: int | None) -> None:
        self._purge_step = step

    @property
    def writer(self):
        if self._writer is None:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(str(self.log_dir), purge_step=self._purge_step)
        return self._writer

    def log_scalars(self, step: int, scalars: dict[str, float]) -> None:
        for k, v in scalars.items():
            self.writer.add_scalar(self.prefix + k, float(v), global_step=int(step))
        self.writer.flush()

    def log_figure(self, step: int, tag: str, figure) -> None:
        self.writer.add_figure(self.prefix + tag, figure, global_step=int(step))
        self.writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
