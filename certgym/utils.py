"""Small shared helpers: a progress bar, a wall-clock timer and a machine description.

Holds `progress` (a dependency-free progress bar on stderr for long loops), `timed` (best-of
timing of a callable) and `machine_info` (what benchmark tables print beside their figures).
"""

from __future__ import annotations

import os
import platform
import sys
import time
from collections.abc import Callable, Iterable, Iterator


def progress(
    items: Iterable, total: int | None = None, desc: str = "", enabled: bool = True
) -> Iterator:
    """Yield from `items`, drawing `desc [#####.....] k/n  elapsed` on stderr.

    The bar is drawn only on a terminal (or when CERTGYM_PROGRESS=1), so logs stay clean.
    """
    if total is None:
        try:
            total = len(items)  # type: ignore[arg-type]
        except TypeError:
            total = None
    show = enabled and (sys.stderr.isatty() or os.environ.get("CERTGYM_PROGRESS") == "1")
    t0 = time.perf_counter()
    k = 0
    for k, item in enumerate(items, 1):
        yield item
        if show:
            el = time.perf_counter() - t0
            if total:
                n = int(30 * k / total)
                bar = "#" * n + "." * (30 - n)
                sys.stderr.write(f"\r{desc} [{bar}] {k}/{total}  {el:6.1f}s")
            else:
                sys.stderr.write(f"\r{desc} {k}  {el:6.1f}s")
            sys.stderr.flush()
    if show and k:
        sys.stderr.write("\n")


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
