"""Fault injection with real SIGKILLs of a training subprocess (experiments/kill_resume.py)."""

import pytest

from tests.experiments import experiment


def load():
    return experiment("kill_resume")


@pytest.mark.slow  # ~75 s: a third of the default run
def test_three_kills_lose_nothing(tmp_path, capsys):
    rc = load().main(["--kills", "3", "--workdir", str(tmp_path), "--episodes", "400"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "OK: 3 SIGKILLs, 400 episodes" in out


@pytest.mark.slow
def test_twenty_kills_in_a_row_lose_nothing(tmp_path, capsys):
    rc = load().main(["--kills", "20", "--workdir", str(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "OK: 20 SIGKILLs" in out
