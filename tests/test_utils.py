"""certgym.utils: progress bars (tqdm on a terminal, a line per stage in a log), stage lines,
thread caps."""

from __future__ import annotations

import pytest

from certgym.utils import limit_threads, progress, stage


def test_progress_in_a_log_prints_one_line_per_stage(monkeypatch, capsys):
    monkeypatch.delenv("CERTGYM_PROGRESS", raising=False)  # pytest's stderr is no terminal
    bar = progress(range(3), desc="reach")
    seen = []
    for t in bar:
        seen.append(t)
        bar.set_postfix(cells=4 * t, split=t)
    assert seen == [0, 1, 2]
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith("reach: 3/3 in ") and err[0].endswith("s (cells=8, split=2)")


def test_progress_on_a_terminal_is_a_tqdm_bar(monkeypatch):
    from tqdm.auto import tqdm

    monkeypatch.setenv("CERTGYM_PROGRESS", "1")
    bar = progress(range(2), total=2, desc="reach")
    assert isinstance(bar, tqdm) and hasattr(bar, "set_postfix")
    assert list(bar) == [0, 1]


def test_progress_off(monkeypatch, capsys):
    assert list(progress([1, 2], enabled=False)) == [1, 2]
    monkeypatch.setenv("CERTGYM_PROGRESS", "0")
    assert list(progress([1, 2])) == [1, 2]
    assert capsys.readouterr().err == ""


def test_stage_reports_its_time_and_failure(monkeypatch, capsys):
    monkeypatch.delenv("CERTGYM_PROGRESS", raising=False)
    with stage("loading policy") as info:
        info["note"] = "shipped"
    assert capsys.readouterr().err.startswith("loading policy: done in ")
    with pytest.raises(KeyError), stage("drawing"):
        raise KeyError("x")
    assert capsys.readouterr().err.startswith("drawing: failed after ")


def test_limit_threads(monkeypatch):
    import torch

    before = torch.get_num_threads()
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        monkeypatch.delenv(var, raising=False)  # conftest set them: start from none
    torch.set_num_threads(2)
    try:
        assert limit_threads(None) is None and torch.get_num_threads() == 2
        assert limit_threads(1) == 1 and torch.get_num_threads() == 1
        import os

        assert os.environ["OMP_NUM_THREADS"] == "1"
    finally:
        torch.set_num_threads(before)
    with pytest.raises(ValueError, match="limit_threads: threads must be an integer >= 1"):
        limit_threads(0)
