"""Progress output: a tqdm bar on a terminal, plain labelled lines in a log, nothing when off."""

import io
import sys

import pytest

from gpreps.data import Episode
from gpreps.errors import ConfigError
from gpreps.learners.reps import ContextualREPS
from gpreps.sources import RealEpisodes
from gpreps.tasks.cannon import CannonTask
from gpreps.trainer import Progress, Trainer

LABEL = "7:algorithm=reps,seed=1"


class Terminal(io.StringIO):
    def isatty(self):
        return True


def trainer(tmp_path, **kw):
    kw = {
        "max_episodes": 60,
        "initial_episodes": 20,
        "episodes_per_update": 20,
        **kw,
    }
    return Trainer(CannonTask(), ContextualREPS(), RealEpisodes(), tmp_path / "run", **kw)


def episodes(n, reward=-1.0):
    return [Episode(i, None, None, reward, {}) for i in range(n)]


def test_a_log_gets_plain_lines_with_the_job_label(tmp_path, monkeypatch):
    err, out = io.StringIO(), io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    monkeypatch.setattr(sys, "stdout", out)
    t = trainer(
        tmp_path,
        max_episodes=120,
        progress_label=LABEL,
        progress_every_episodes=50,
        progress_every_s=1e6,
    )
    t.run()
    text = err.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert all(line.startswith(f"[job {LABEL}] ") for line in lines), lines
    # the start, after 50 and 100 episodes, the end
    assert len(lines) == 4, lines
    assert "0/120 episodes" in lines[0] and "starting" in lines[0]
    assert "50/120 episodes, reward " in lines[1] and "eval error" in lines[1]
    assert lines[-1].startswith(f"[job {LABEL}] 120/120 episodes") and lines[-1].endswith("done")
    assert out.getvalue().splitlines()[0] == f"gpreps: run dir {(tmp_path / 'run').absolute()}"


def test_the_run_dir_is_printed_before_the_first_episode(tmp_path, monkeypatch):
    out = io.StringIO()
    monkeypatch.setattr(sys, "stdout", out)
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    seen = []

    class Spy(CannonTask):
        def simulate(self, contexts, omegas, generator=None):
            seen.append(out.getvalue())
            return super().simulate(contexts, omegas, generator)

    Trainer(Spy(), ContextualREPS(), RealEpisodes(), tmp_path / "r", max_episodes=20).run()
    assert seen[0] == f"gpreps: run dir {(tmp_path / 'r').absolute()}\n"


def test_lines_without_a_label_start_with_gpreps(tmp_path, monkeypatch):
    err = io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    trainer(tmp_path, max_episodes=40).run()
    lines = err.getvalue().splitlines()
    assert lines and all(line.startswith("gpreps: ") for line in lines)


def test_a_terminal_still_gets_the_tqdm_bar(tmp_path, monkeypatch):
    err = Terminal()
    monkeypatch.setattr(sys, "stderr", err)
    trainer(tmp_path, max_episodes=40, progress_label=LABEL).run()
    text = err.getvalue()
    assert "\r" in text  # redrawn in place
    assert "real episodes" in text and "40/40" in text
    assert "episodes, reward" not in text  # no plain lines


def test_progress_false_prints_nothing(tmp_path, monkeypatch):
    err, out = Terminal(), io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    monkeypatch.setattr(sys, "stdout", out)
    trainer(tmp_path, max_episodes=40, progress=False, progress_label=LABEL).run()
    assert err.getvalue() == "" and out.getvalue() == ""


def test_lines_are_bounded_for_a_long_run():
    """1000 episodes over 500 s: at most 1000/50 + 500/60 + 2 lines, a few kB, no '\\r'."""
    clock = [0.0]
    buf = io.StringIO()
    p = Progress(
        1000,
        0,
        label="3",
        every_episodes=50,
        every_s=60.0,
        elapsed=lambda: clock[0],
        stream=buf,
    )
    p.start()
    for _ in range(1000):
        clock[0] += 0.5
        p.episodes(episodes(1))
    p.finish()
    lines = buf.getvalue().splitlines()
    assert 20 <= len(lines) <= 1000 / 50 + 500 / 60 + 2
    assert len(buf.getvalue()) < 3000 and "\r" not in buf.getvalue()
    assert all(line.startswith("[job 3] ") for line in lines)


def test_slow_episodes_get_a_line_every_few_seconds():
    """One episode every 10 s, a line every 30 s (the episode count never reached)."""
    clock = [0.0]
    buf = io.StringIO()
    p = Progress(30, 0, every_episodes=1000, every_s=30.0, elapsed=lambda: clock[0], stream=buf)
    p.start()
    for _ in range(30):
        clock[0] += 10.0
        p.episodes(episodes(1, reward=-0.25))
    p.finish()
    lines = buf.getvalue().splitlines()
    assert len(lines) == 1 + 9 + 1  # the start, every third episode before the last, the end
    assert lines[1] == "gpreps: 3/30 episodes, reward -0.25, 30 s"
    assert lines[-2].startswith("gpreps: 27/30 episodes")
    assert lines[-1] == "gpreps: 30/30 episodes, reward -0.25, 5.0 min, done"


def test_progress_settings_are_checked(tmp_path):
    with pytest.raises(ConfigError, match="progress_every_episodes"):
        trainer(tmp_path, progress_every_episodes=0)
    with pytest.raises(ConfigError, match="progress_every_s"):
        trainer(tmp_path, progress_every_s=0)
    with pytest.raises(ConfigError, match="figure_every"):
        trainer(tmp_path, figure_every=-1)


def test_a_long_update_gets_heartbeat_lines_and_they_stop_with_it():
    """Progress.working: plain lines '..., update 3 running for N s' every every_s while the
    block runs (a PILCO update can take minutes), none after it; nothing when off."""
    import time

    stream = io.StringIO()
    p = Progress(40, 10, every_s=0.05, stream=stream)
    with p.working("update 3"):
        deadline = time.monotonic() + 20.0
        while "update 3 running for" not in stream.getvalue() and time.monotonic() < deadline:
            time.sleep(0.01)
    lines = stream.getvalue().splitlines()
    assert lines and "10/40 episodes" in lines[0] and "update 3 running for" in lines[0]
    n = len(lines)
    time.sleep(0.2)
    assert len(stream.getvalue().splitlines()) == n  # stopped with the block
    off = io.StringIO()
    with Progress(40, 10, every_s=0.01, stream=off, enabled=False).working("update 1"):
        time.sleep(0.05)
    assert off.getvalue() == ""
