"""The background verification process: `Worker` (start it on a `Job`, submit a snapshot,
poll for the record, close), its shutdown and its loop.

A forked worker inherits the job as it is (pose maps and step functions may be lambdas);
under spawn it is pickled. The worker ignores SIGINT (Ctrl-C reaches the whole process group;
the training process decides when it stops), runs one torch thread at a lower priority, and
exits when asked, when the training process's end of the pipe closes, or at the interpreter's
exit (a daemon process, and a `weakref.finalize` that terminates a busy one).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import pickle
import signal
import sys
import time
import weakref

import torch

from certgym.callbacks.run import Job, certify, failure

# how much lower the background worker's scheduling priority is by default (os.nice): on a
# busy machine training keeps the CPU it needs and verification takes what is left
WORKER_NICE = 10


class Worker:
    """The background verification process and its pipe; one run in flight at most.

    Messages are pickled by hand (`send_bytes`): through `Connection.send`, torch would move
    the actor's tensors into shared memory."""

    def __init__(self, job: Job, method: str, nice: int):
        ctx = mp.get_context(method)
        self._conn, child = ctx.Pipe()
        # a forked child inherits our end too and must close it, or it never sees us go
        ours = self._conn if method == "fork" else None
        self.process = ctx.Process(
            target=_worker_main, args=(child, job, nice, ours), name="certgym-cert", daemon=True
        )
        self.process.start()
        child.close()
        self.in_flight: int | None = None
        self._skipped, self._t0 = 0, 0.0
        self._state = {"busy": False}
        self._stop = weakref.finalize(self, _shutdown, self.process, self._conn, self._state)

    @property
    def alive(self) -> bool:
        return self.process.is_alive()

    def submit(self, timesteps: int, actor, skipped: int) -> None:
        self._conn.send_bytes(pickle.dumps((timesteps, actor), pickle.HIGHEST_PROTOCOL))
        self.in_flight, self._skipped, self._t0 = timesteps, skipped, time.perf_counter()
        self._state["busy"] = True

    def poll(self, timeout: float | None = 0.0) -> dict | None:
        """The record of the run in flight if it is back (waiting up to `timeout` seconds;
        None: as long as it takes), else None."""
        if self.in_flight is None:
            return None
        try:
            if not self._conn.poll(timeout):
                return None
            rec = pickle.loads(self._conn.recv_bytes())
        except (EOFError, OSError):
            self.process.join(1.0)
            rec = failure(
                self.in_flight,
                RuntimeError(f"the background worker stopped (exit code {self.process.exitcode})"),
                time.perf_counter() - self._t0,
            )
        except Exception as err:  # noqa: BLE001 (a record that does not unpickle)
            rec = failure(self.in_flight, err, time.perf_counter() - self._t0)
        rec["timesteps"], rec["skipped"] = self.in_flight, self._skipped
        self.in_flight = None
        self._state["busy"] = False
        return rec

    def close(self) -> None:
        self._stop()


def _shutdown(process, conn, state: dict, grace: float = 5.0) -> None:
    """Stop a worker: an idle one is asked to (an empty message) and joined; a busy one, or
    one that does not stop, is terminated."""
    if not state["busy"]:
        with contextlib.suppress(OSError, ValueError):
            conn.send_bytes(b"")
        process.join(grace)
    if process.is_alive():
        process.terminate()
        process.join(grace)
    if process.is_alive():
        process.kill()
        process.join()
    conn.close()


def _worker_main(conn, job: Job, nice: int = 0, ours=None) -> None:
    """The worker's loop: verify each (timesteps, actor) it is sent and send the record back;
    stop on an empty message, or when the training process has gone."""
    if ours is not None:
        ours.close()
    # Ctrl-C reaches the whole process group; the training process decides when we stop
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with contextlib.suppress(OSError):
        os.nice(nice)
    torch.set_num_threads(1)  # also keeps a forked OpenMP runtime out of parallel regions
    if "matplotlib.pyplot" in sys.modules:  # an interactive backend has no place here
        sys.modules["matplotlib.pyplot"].switch_backend("agg")
    broken = None
    try:
        job = job.built()
    except Exception as err:  # noqa: BLE001 (reported with every request)
        broken = err
    while True:
        try:
            msg = conn.recv_bytes()
        except (EOFError, OSError):
            return
        if not msg:
            return
        timesteps = -1
        try:
            timesteps, actor = pickle.loads(msg)
            if broken is not None:
                raise broken
        except Exception as err:  # noqa: BLE001
            rec = failure(timesteps, err, 0.0)
        else:
            rec = certify(job, actor, timesteps)
        try:
            blob = pickle.dumps(rec, pickle.HIGHEST_PROTOCOL)
        except Exception as err:  # noqa: BLE001
            blob = pickle.dumps(failure(timesteps, err, rec["seconds"]))
        try:
            conn.send_bytes(blob)
        except (OSError, ValueError):
            return
