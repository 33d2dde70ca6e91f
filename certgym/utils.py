"""Small shared helpers: progress bars, stage lines, thread caps, a timer and a machine line.

Holds `progress` (a `tqdm` bar on a terminal, the library SB3's `progress_bar=True` uses; in a
log, one line when the stage ends), `stage` (a context manager that reports one stage of work,
such as loading a policy, in the same two styles), `guess_angles` (the state variables that
reports show in degrees), `limit_threads` (cap torch's and the BLAS libraries' threads, so
parallel jobs do not oversubscribe the cores), `kept_heap` (freed memory kept in the process
while a reach run allocates), `timed` (best-of timing of a callable) and `machine_info` (what
benchmark tables print beside their figures).
Nothing here imports torch until it is needed.
"""

from __future__ import annotations

import ctypes
import os
import platform
import re
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager

# the thread-count variables of OpenMP and the BLAS libraries torch and numpy may use
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def _interactive(stream=None) -> bool:
    """Bars are drawn on a terminal, or everywhere when CERTGYM_PROGRESS=1 (=0: never)."""
    forced = os.environ.get("CERTGYM_PROGRESS")
    if forced in ("0", "1"):
        return forced == "1"
    stream = stream or sys.stderr
    return bool(getattr(stream, "isatty", lambda: False)())


def _fmt_postfix(postfix: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in postfix.items())


class _Lines:
    """The progress of a loop in a log: no bar, one line on stderr when the loop ends,
    `desc: k/n in 1.2 s (cells=16, ...)` with the last postfix. Has tqdm's `set_postfix`."""

    def __init__(self, items: Iterable, total: int | None, desc: str):
        self.items, self.total, self.desc = items, total, desc
        self.postfix: dict = {}

    def set_postfix(self, ordered_dict=None, refresh: bool = True, **kwargs) -> None:
        self.postfix = {**dict(ordered_dict or {}), **kwargs}

    def __len__(self) -> int:
        return self.total or 0

    def __iter__(self) -> Iterator:
        t0 = time.perf_counter()
        k = 0
        try:
            for item in self.items:
                k += 1
                yield item
        finally:
            if k:
                n = f"{k}/{self.total}" if self.total else f"{k}"
                extra = f" ({_fmt_postfix(self.postfix)})" if self.postfix else ""
                sys.stderr.write(
                    f"{self.desc or 'progress'}: {n} in {time.perf_counter() - t0:.1f} s{extra}\n"
                )
                sys.stderr.flush()


def progress(items: Iterable, total: int | None = None, desc: str = "", enabled: bool = True):
    """Iterate over `items` with progress on stderr.

    On a terminal: a `tqdm` bar (`desc  40%|####      | 4/10 [00:02<00:03, cells=16]`). In a log
    (no terminal): one line when the loop ends, `desc: 10/10 in 5.2 s (cells=16)`. Force either
    with CERTGYM_PROGRESS=1 (bars) or =0 (nothing). Not `enabled`: plain iteration.

    The returned object is iterable; when it has `set_postfix` (both styles do), callers may
    report per-iteration figures with `bar.set_postfix(cells=..., ...)`.
    """
    if total is None:
        try:
            total = len(items)  # type: ignore[arg-type]
        except TypeError:
            total = None
    if not enabled or os.environ.get("CERTGYM_PROGRESS") == "0":
        return iter(items)
    if _interactive():
        from tqdm.auto import tqdm

        return tqdm(items, total=total, desc=desc, leave=True, dynamic_ncols=True)
    return _Lines(items, total, desc)


@contextmanager
def stage(desc: str, enabled: bool = True):
    """Report one stage of work on stderr: `desc ...` then `done in 1.2 s` (one line in a log).

    Yields a dict; whatever the block puts under "note" is printed after the time."""
    info: dict = {}
    if not enabled or os.environ.get("CERTGYM_PROGRESS") == "0":
        yield info
        return
    tty = _interactive()
    if tty:
        sys.stderr.write(f"{desc} ...")
        sys.stderr.flush()
    t0 = time.perf_counter()
    ok = False
    try:
        yield info
        ok = True
    finally:
        dt = time.perf_counter() - t0
        note = f" ({info['note']})" if info.get("note") else ""
        end = f"done in {dt:.1f} s{note}" if ok else f"failed after {dt:.1f} s"
        sys.stderr.write(f" {end}\n" if tty else f"{desc}: {end}\n")
        sys.stderr.flush()


_ANGLE = re.compile(r"^(theta|phi|psi|alpha|beta|gamma|angle|yaw|pitch|roll)_?\d*$")


def guess_angles(names) -> tuple[str, ...]:
    """The state variables whose names say they are angles (theta, theta1, phi, angle, yaw,
    ...; not their velocities), which reports show in degrees beside radians.

    >>> guess_angles(("x", "x_dot", "theta", "theta_dot", "theta2", "angle"))
    ('theta', 'theta2', 'angle')
    """
    return tuple(n for n in names if _ANGLE.match(n))


def limit_threads(n: int | None) -> int | None:
    """Cap the threads of torch (now, and in torch imported later) and of OpenMP/BLAS in child
    processes at `n`; None changes nothing. Returns n.

    A sweep that runs k jobs at once on c cores should give each job c // k threads: the small
    matrix products of a verification run slower, not faster, when threads outnumber cores.
    """
    if n is None:
        return None
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"limit_threads: threads must be an integer >= 1 or None, got {n!r}")
    for var in THREAD_VARS:
        os.environ[var] = str(n)
    if "torch" in sys.modules:
        import torch

        torch.set_num_threads(n)
    return n


# glibc's mallopt parameters, and the thresholds its own adjustment never goes beyond
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_MAX, _TRIM_MAX = 32 << 20, 64 << 20
_HEAP = {"depth": 0, "libc": False, "set": False}
_HEAP_LOCK = threading.Lock()


def _glibc():
    """The C library when it is glibc (with mallopt and malloc_trim), else None."""
    if _HEAP["libc"] is False:
        lib = None
        try:
            c = ctypes.CDLL(None)
            if all(hasattr(c, f) for f in ("gnu_get_libc_version", "mallopt", "malloc_trim")):
                lib = c
        except OSError:
            pass
        _HEAP["libc"] = lib
    return _HEAP["libc"]


@contextmanager
def kept_heap():
    """Keep freed memory in the process while the block runs; hand it back at the end.

    A reach run allocates and frees tensors of 1 to 50 MB thousands of times. glibc serves
    blocks above its mmap threshold with fresh pages from the kernel and gives the free top
    of its heap back above its trim threshold; either way the next tensor faults its pages in
    again, zeroed by the kernel: 5 to 7 s of system time in a 60 s run (CartPole 25 px, 384
    cells; about 1 s with this). Inside the block (nested blocks count once) both thresholds
    are out of reach. At its end they are set to 32 and 64 MiB, the ceilings of glibc's own
    adjustment (which setting them turns off for the process), and `malloc_trim` returns the
    free memory. Outside glibc, or with CERTGYM_KEEP_HEAP=0 (a process that sets its own
    thresholds), nothing changes."""
    libc = None if os.environ.get("CERTGYM_KEEP_HEAP") == "0" else _glibc()
    if libc is None:
        yield
        return
    with _HEAP_LOCK:
        _HEAP["depth"] += 1
        # the mmap threshold first: a trim threshold set alone would fix it at 128 KiB
        if _HEAP["depth"] == 1:
            _HEAP["set"] = any(
                libc.mallopt(_M_MMAP_THRESHOLD, ctypes.c_int(v)) for v in (2**31 - 1, _MMAP_MAX)
            )
            if _HEAP["set"]:
                libc.mallopt(_M_TRIM_THRESHOLD, ctypes.c_int(2**31 - 1))
    try:
        yield
    finally:
        with _HEAP_LOCK:
            _HEAP["depth"] -= 1
            if _HEAP["depth"] == 0 and _HEAP["set"]:
                libc.mallopt(_M_MMAP_THRESHOLD, ctypes.c_int(_MMAP_MAX))
                libc.mallopt(_M_TRIM_THRESHOLD, ctypes.c_int(_TRIM_MAX))
                libc.malloc_trim(ctypes.c_size_t(0))


def timed(fn: Callable[[], object], repeat: int = 3, warmup: int = 1) -> float:
    """Best wall-clock seconds of `fn()` over `repeat` runs, after `warmup` runs."""
    for _ in range(warmup):
        fn()
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def machine_info() -> str:
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return (
        f"{cpu}; {os.cpu_count()} cores, torch {torch.__version__} with "
        f"{torch.get_num_threads()} threads; Python {platform.python_version()}"
    )
