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

import background

from certgym.utils import limit_threads

limit_threads(1)


def pytest_collection_finish(session):
    opt = session.config.option
    if not any(
        getattr(opt, k, False) for k in ("collectonly", "setupplan", "setuponly", "showfixtures")
    ):
        # pytest's own tmp_path_factory (the one behind the `tmp_path_factory` fixture)
        background.start(session.items, session.config._tmp_path_factory.mktemp("background"))


def pytest_unconfigure(config):
    background.stop()
