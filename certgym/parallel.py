"""Spreading work over worker processes: one `fn` over many chunks, results in input order.

Holds `Workers` (a pool for repeated maps: `none` runs in this process, `joblib` in local
processes through loky, `ray` as Ray tasks on a local cluster started on demand or on an
existing one by address), `map_chunks` (one map with a pool made and closed around it) and
`BACKENDS`. The reach loop uses it to send the cells of a step out in batches
(`ReachConfig.workers`, `n_workers`).

`fn` is serialised once per map with cloudpickle, so it may be a bound method of an object
holding a torch network and a scene whose entities hold lambdas; the chunks and the results
are pickled by the backend (numpy arrays and tensors are fine). Each worker caps torch at
`threads` threads (default 1), so n_workers workers do not oversubscribe the cores.

    >>> from certgym.parallel import map_chunks
    >>> map_chunks(lambda c: [x * x for x in c], [[1, 2], [3]], backend="none")
    [[1, 4], [9]]

A local Ray cluster started here gives its workers this process's import path (as loky does);
on an existing cluster, whatever fn refers to must be importable on its nodes. A pool
started here is shut down by `close()` (or the `with` block): loky's workers are left
to joblib's reusable executor (they exit when idle), a Ray cluster started here is shut down,
and one given by address is left running.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from certgym.options import WORKERS

BACKENDS = WORKERS  # ("none", "joblib", "ray")
_EXTRA = {"joblib": "joblib", "ray": "ray"}


def _call(blob: bytes, chunk, threads: int | None, home: int | None = None):
    """Run in a worker: cap the threads, load fn, apply it to the chunk. `home` is the pid of
    the process that made the pool: where joblib runs a task there (a pool of one worker), its
    threads are left alone."""
    import cloudpickle

    away = os.getpid() != home
    if threads and away:
        from certgym.utils import limit_threads

        limit_threads(threads)
    fn = _FN_CACHE.get(blob)
    if fn is None:
        fn = cloudpickle.loads(blob)
        _FN_CACHE.clear()  # keep one: a worker serves one map at a time
        _FN_CACHE[blob] = fn
    return fn(chunk)


# a worker's last fn, by its bytes, so the chunks of one map unpickle it once per worker
_FN_CACHE: dict = {}


class Workers:
    """A pool of workers for `map(fn, chunks)`.

    Args:
        backend: "none" (this process, in order), "joblib" (local processes, loky) or "ray".
        n_workers: processes (joblib), or the CPUs of a local Ray cluster started here (one
            task per CPU; on an existing cluster, its own CPUs decide).
        address: ray only: an existing cluster ("auto", "host:port"); None starts a local one
            with n_workers CPUs (if Ray is not initialised in this process yet).
        threads: torch threads in each worker (None: leave the worker's default).

    Example:
        >>> with Workers("none") as w:
        ...     w.map(len, [[1, 2, 3], [4]])
        [3, 1]
    """

    def __init__(
        self,
        backend: str = "none",
        n_workers: int = 2,
        address: str | None = None,
        threads: int | None = 1,
    ):
        if backend not in BACKENDS:
            raise ValueError(f"Workers: backend must be one of {BACKENDS}, got {backend!r}")
        if isinstance(n_workers, bool) or not isinstance(n_workers, int) or n_workers < 1:
            raise ValueError(f"Workers: n_workers must be an integer >= 1, got {n_workers!r}")
        if threads is not None and (
            isinstance(threads, bool) or not isinstance(threads, int) or threads < 1
        ):
            raise ValueError(f"Workers: threads must be an integer >= 1 or None, got {threads!r}")
        if address is not None and backend != "ray":
            raise ValueError(f"Workers: address is for the ray backend, not {backend!r}")
        self.backend, self.n_workers, self.address, self.threads = (
            backend,
            n_workers,
            address,
            threads,
        )
        self._started_ray = False
        self._parallel = None
        self._remote = None
        self._closed = False
        if backend in _EXTRA:
            _require(backend)
        if backend == "ray":
            self._start_ray()

    # ---------------------------------------------------------------------------- set-up
    def _start_ray(self) -> None:
        import ray

        if ray.is_initialized():
            return
        kwargs: dict = {"include_dashboard": False, "log_to_driver": False}
        if self.address is None:
            kwargs["num_cpus"] = self.n_workers
            # the workers see this process's import path, as loky's do, so that fn may refer
            # to modules importable here only (a script's folder, tests/); on an existing
            # cluster, its nodes' environment decides
            path = os.pathsep.join(p for p in sys.path if p)
            kwargs["runtime_env"] = {"env_vars": {"PYTHONPATH": path}}
        else:
            kwargs["address"] = self.address
        ray.init(**kwargs)
        self._started_ray = True

    def _joblib(self):
        if self._parallel is None:
            from joblib import Parallel

            self._parallel = Parallel(n_jobs=self.n_workers, backend="loky")
        return self._parallel

    # ------------------------------------------------------------------------------- map
    def map(self, fn: Callable, chunks: Sequence) -> list:
        """[fn(c) for c in chunks], computed by the workers; in the input order. An exception
        raised by fn in a worker is raised here."""
        if self._closed:
            raise RuntimeError("Workers: map after close()")
        chunks = list(chunks)
        if self.backend == "none" or not chunks:
            return [fn(c) for c in chunks]
        import cloudpickle

        blob = cloudpickle.dumps(fn)
        if self.backend == "joblib":
            from joblib import delayed

            home = os.getpid()
            return list(self._joblib()(delayed(_call)(blob, c, self.threads, home) for c in chunks))
        import ray

        if self._remote is None:
            self._remote = ray.remote(num_cpus=1)(_call)
        ref = ray.put(blob)  # one copy in the object store for every task of this map
        home = os.getpid()
        return ray.get([self._remote.remote(ref, c, self.threads, home) for c in chunks])

    # ---------------------------------------------------------------------------- close
    def close(self) -> None:
        """Shut down what this pool started (a Ray cluster started here); idempotent."""
        if self._closed:
            return
        self._closed = True
        self._parallel = None
        if self._started_ray:
            import ray

            ray.shutdown()
            self._started_ray = False

    def __enter__(self) -> Workers:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Workers({self.backend!r}, n_workers={self.n_workers}, address={self.address!r})"


def _require(backend: str) -> None:
    try:
        __import__(_EXTRA[backend])
    except ImportError:
        raise ImportError(
            f'the {backend!r} backend needs {_EXTRA[backend]}: pip install -e ".[{backend}]"'
        ) from None


def map_chunks(
    fn: Callable,
    chunks: Sequence,
    backend: str = "none",
    n_workers: int = 2,
    address: str | None = None,
    threads: int | None = 1,
) -> list[Any]:
    """[fn(c) for c in chunks] on `backend`'s workers, in the input order; the pool is made
    and closed around this one map (use `Workers` to keep one for many maps)."""
    with Workers(backend, n_workers, address, threads) as w:
        return w.map(fn, chunks)
