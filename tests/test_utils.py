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


class _FakeLibc:
    """Records mallopt and malloc_trim calls; `accept` says which mmap thresholds glibc takes."""

    def __init__(self, accept=lambda v: True):
        self.calls, self.accept = [], accept

    def mallopt(self, param, value):
        self.calls.append(("mallopt", param, value.value))
        return int(param != -3 or self.accept(value.value))

    def malloc_trim(self, pad):
        self.calls.append(("trim", pad.value))
        return 1


def test_kept_heap_raises_the_thresholds_once_and_restores_them(monkeypatch):
    """The outermost block raises the mmap threshold, then the trim one; nested blocks change
    nothing; the end (after an error too) sets glibc's ceilings and trims."""
    from certgym import utils

    fake = _FakeLibc()
    monkeypatch.setitem(utils._HEAP, "libc", fake)
    with pytest.raises(RuntimeError):
        with utils.kept_heap():
            with utils.kept_heap():
                assert fake.calls == [("mallopt", -3, 2**31 - 1), ("mallopt", -1, 2**31 - 1)]
            assert len(fake.calls) == 2
            raise RuntimeError("inside")
    assert fake.calls[2:] == [
        ("mallopt", -3, 32 << 20),
        ("mallopt", -1, 64 << 20),
        ("trim", 0),
    ]
    assert utils._HEAP["depth"] == 0


def test_kept_heap_leaves_a_libc_alone_that_refuses_the_mmap_threshold(monkeypatch):
    """Setting the trim threshold alone would pin the mmap one at 128 KiB: when glibc refuses
    every mmap threshold offered, nothing is set, and nothing is restored."""
    from certgym import utils

    fake = _FakeLibc(accept=lambda v: v <= 32 << 20)
    monkeypatch.setitem(utils._HEAP, "libc", fake)
    with utils.kept_heap():
        pass
    assert [c[:2] for c in fake.calls[:3]] == [("mallopt", -3), ("mallopt", -3), ("mallopt", -1)]
    fake = _FakeLibc(accept=lambda v: False)
    monkeypatch.setitem(utils._HEAP, "libc", fake)
    with utils.kept_heap():
        pass
    assert fake.calls == [("mallopt", -3, 2**31 - 1), ("mallopt", -3, 32 << 20)]


def test_kept_heap_off_with_the_environment_variable(monkeypatch):
    from certgym import utils

    fake = _FakeLibc()
    monkeypatch.setitem(utils._HEAP, "libc", fake)
    monkeypatch.setenv("CERTGYM_KEEP_HEAP", "0")
    with utils.kept_heap():
        pass
    assert fake.calls == []
    monkeypatch.setenv("CERTGYM_KEEP_HEAP", "1")
    with utils.kept_heap():
        pass
    assert len(fake.calls) == 5


def test_kept_heap_finds_glibc_here_or_does_nothing():
    from certgym import utils

    lib = utils._glibc()
    assert lib is None or hasattr(lib, "malloc_trim")
    with utils.kept_heap():
        x = bytearray(100 << 20)  # above glibc's mmap ceiling
    assert len(x) == 100 << 20
