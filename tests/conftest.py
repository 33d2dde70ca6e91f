"""The test session's set-up: one torch thread, and the command-line tests' child processes
started in the background (`background.py`) once collection has chosen the tests.

One thread because the suite's tensors are tiny: on this project's 2-core machine, OpenMP's
second thread cost more than it gained (the default run took 180 s with one thread against
207 s with two, one run each, one after the other; the tests' own times summed to 171 against
193 s), and it leaves the other core to the child processes. The variables are set before torch
is imported, so the children inherit them. A test that needs more threads sets them itself
(tests/reach/test_check.py).
"""

from __future__ import annotations

import os

import background

from certgym.utils import limit_threads

limit_threads(1)


def pytest_collection_finish(session):
    # SB3 makes a log folder in the system temp directory on every `learn` without a
    # tensorboard_log (SB3_LOGDIR names another): keep them in pytest's own, which it prunes
    factory = session.config._tmp_path_factory  # (the one behind `tmp_path_factory`)
    os.environ.setdefault("SB3_LOGDIR", str(factory.mktemp("sb3")))
    opt = session.config.option
    if not any(
        getattr(opt, k, False) for k in ("collectonly", "setupplan", "setuponly", "showfixtures")
    ):
        background.start(session.items, factory.mktemp("background"))


def pytest_unconfigure(config):
    background.stop()
