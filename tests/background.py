"""Command-line tests' child processes, run ahead of their tests on the idle core.

The suite runs torch on one thread (`conftest.py`), so one of the two cores is free. A test
that runs a command declares it with `Command`, at module level:

    VERIFY = Command("verify", lambda d: [sys.executable, "verify/verify.py", f"out={d}"])

    @VERIFY.test
    def test_verify():
        out, d = VERIFY.result()
        assert out.returncode == 0

Once collection has chosen the tests, `start` runs the commands of the chosen ones one after
another in a background thread, each in a fresh folder `d` of its own, with the suite's
environment (one OpenMP thread). `result()` waits for that run (or runs the command itself if
nothing started it, e.g. under `--collect-only`), and returns the `CompletedProcess` and `d`.
A test's assertions are the same as if it had run the command itself; only when it runs moves.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_COMMANDS: dict[str, Command] = {}
_ROOT_DIR: list[Path] = []  # the session's scratch folder, made on first use
_RUNNING: list[subprocess.Popen] = []


def _scratch() -> Path:
    if not _ROOT_DIR:
        _ROOT_DIR.append(Path(tempfile.mkdtemp(prefix="certgym-tests-")))
    return _ROOT_DIR[0]


class Command:
    """A command `argv(d)` (d: its own empty folder), run from the repository's root with
    `env` added to the environment, within `timeout` seconds."""

    def __init__(
        self,
        name: str,
        argv: Callable[[Path], list[str]],
        env: dict | None = None,
        timeout: float = 600,
    ):
        if name in _COMMANDS:
            raise ValueError(f"Command: the name {name!r} is taken")
        self.name, self.argv, self.env, self.timeout = name, argv, env or {}, timeout
        self._done = threading.Event()
        self._started = False
        self._out: tuple[subprocess.CompletedProcess, Path] | BaseException | None = None
        _COMMANDS[name] = self

    def test(self, fn):
        """Mark `fn` as the test that checks this command's result."""
        fn._background = self
        return fn

    def _run(self) -> None:
        d = _scratch() / self.name
        d.mkdir()
        try:
            proc = subprocess.Popen(
                self.argv(d),
                cwd=ROOT,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                env={**os.environ, **self.env},
            )
            _RUNNING.append(proc)
            try:
                stdout, stderr = proc.communicate(timeout=self.timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
                raise
            finally:
                _RUNNING.remove(proc)
            self._out = (subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr), d)
        except BaseException as err:  # noqa: BLE001 (re-raised in the test that waits)
            self._out = err
        finally:
            self._done.set()

    def result(self) -> tuple[subprocess.CompletedProcess, Path]:
        if not self._started:  # nothing started it: run it here
            self._started = True
            self._run()
        self._done.wait()
        if isinstance(self._out, BaseException):
            raise self._out
        return self._out


def start(items) -> None:
    """Run, one after another in a background thread, the commands of the chosen tests (in
    the tests' order)."""
    todo = []
    for item in items:
        cmd = getattr(getattr(item, "function", None), "_background", None)
        if cmd is not None and not cmd._started and cmd not in todo:
            cmd._started = True
            todo.append(cmd)
    if todo:
        threading.Thread(target=lambda: [c._run() for c in todo], daemon=True).start()


def stop() -> None:
    """Kill a command still running (an interrupted session) and remove the scratch folder."""
    for proc in list(_RUNNING):
        proc.kill()
    if _ROOT_DIR:
        shutil.rmtree(_ROOT_DIR[0], ignore_errors=True)


__all__ = ["Command", "start", "stop"]
