"""certgym.parallel: every available backend gives the serial map's results, in the input
order, for a bound method of an object holding a torch network and a scene whose entities
hold lambdas; errors come back; bad arguments are named. (joblib is skipped without the
`joblib` extra; Ray without the `ray` extra, and slow-marked: it starts a local cluster.)"""

from __future__ import annotations

import sys

import cloudpickle
import pytest
import torch

from certgym.parallel import BACKENDS, Workers, _require, map_chunks
from certgym.scene import make_scene, render


class Observer:
    """A torch network over the rendered scene: what the reach loop will send to workers."""

    def __init__(self, size=10):
        torch.manual_seed(0)
        self.scene = make_scene("pendulum", size)  # its entities' pose maps are lambdas
        self.net = torch.nn.Sequential(
            torch.nn.Linear(3 * size * size, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2)
        ).double()

    def outputs(self, states: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.net(render(self.scene, states).image.flatten(1))


def _chunks(n=5):
    g = torch.Generator().manual_seed(1)
    # chunks of different sizes, so an order mix-up cannot go unnoticed
    return [torch.rand(k + 1, 2, generator=g, dtype=torch.float64) for k in range(n)]


def _same(a, b):
    return len(a) == len(b) and all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_the_work_pickles_with_cloudpickle():
    obs = Observer()
    fn = cloudpickle.loads(cloudpickle.dumps(obs.outputs))
    c = _chunks(1)[0]
    assert torch.equal(fn(c), obs.outputs(c))


def test_none_backend_is_the_serial_map():
    obs = Observer()
    chunks = _chunks()
    assert _same(map_chunks(obs.outputs, chunks, backend="none"), [obs.outputs(c) for c in chunks])
    assert map_chunks(obs.outputs, [], backend="none") == []


def _backend_params():
    out = []
    for b in BACKENDS:
        marks = [pytest.mark.slow] if b in ("ray", "joblib") else []
        out.append(pytest.param(b, marks=marks))
    return out


@pytest.mark.parametrize("backend", _backend_params())
def test_every_backend_gives_the_serial_results_in_order(backend):
    if backend != "none":
        pytest.importorskip(backend)
    obs = Observer()
    chunks = _chunks()
    serial = [obs.outputs(c) for c in chunks]
    with Workers(backend, n_workers=2) as w:
        first = w.map(obs.outputs, chunks)
        again = w.map(obs.outputs, chunks[::-1])  # the pool serves a second map
    assert _same(first, serial)
    assert _same(again, serial[::-1])
    if backend == "ray":
        import ray

        assert not ray.is_initialized()  # the cluster it started is shut down


def _boom(c):
    raise ValueError(f"bad chunk {c}")


@pytest.mark.parametrize("backend", _backend_params())
def test_a_workers_error_comes_back(backend):
    if backend != "none":
        pytest.importorskip(backend)
    with Workers(backend, n_workers=2) as w, pytest.raises(Exception, match="bad chunk 3"):
        w.map(_boom, [3])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"backend": "dask"}, r"Workers: backend must be one of \('none', 'joblib', 'ray'\)"),
        ({"n_workers": 0}, "Workers: n_workers must be an integer >= 1, got 0"),
        ({"n_workers": True}, "Workers: n_workers must be an integer >= 1, got True"),
        ({"threads": 0}, "Workers: threads must be an integer >= 1 or None, got 0"),
        ({"address": "auto"}, "Workers: address is for the ray backend, not 'none'"),
    ],
)
def test_bad_arguments_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Workers(**kwargs)


def test_map_after_close_is_refused():
    w = Workers("none")
    w.close()
    w.close()  # idempotent
    with pytest.raises(RuntimeError, match="Workers: map after close"):
        w.map(len, [[1]])


def test_a_missing_extra_names_the_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now fails
    with pytest.raises(
        ImportError, match=r"the 'ray' backend needs ray: pip install -e \"\.\[ray\]\""
    ):
        _require("ray")


def _settings(_):
    import os

    return os.getpid(), torch.get_num_threads()


@pytest.mark.slow
def test_joblib_workers_cap_their_threads_and_leave_this_process_alone():
    """A worker process caps its torch threads; where joblib runs the one job of a one-worker
    pool in this process, this process keeps its threads."""
    pytest.importorskip("joblib")
    import os

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with Workers("joblib", n_workers=2, threads=1) as w:
            got = w.map(_settings, [0, 1, 2])
        assert all(pid != os.getpid() and n == 1 for pid, n in got)
        with Workers("joblib", n_workers=1, threads=1) as w:
            ((pid, n),) = w.map(_settings, [0])
        if pid == os.getpid():
            assert n == 2
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
