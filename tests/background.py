"""Command-line tests' child processes, run ahead of their tests on the idle core.

The suite runs torch on one thread (`conftest.py`), so one of the two cores is free. A test
that runs a command declares it with `Command`, at module level:

    VERIFY = Command("verify", lambda d: [sys.executable, "verify/verify.py", f"out={d}"])

    @VERIFY.test
    def test_verify():
        out, d = VERIFY.result()
        assert out.returncode == 0

Once collection has chosen the tests, `start` runs the commands of the chosen ones one after
another in a background thread, each in a fresh folder `d` of its own (under pytest's basetemp),
with the suite's environment (one OpenMP thread), in a process group of its own that `stop`
kills when the session ends early. `result()` waits for that run (or runs the command itself if
nothing started it, e.g. under `--collect-only`), and returns the `CompletedProcess` and `d`.
A test's assertions are the same as if it had run the command itself; only when it runs moves.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_COMMANDS: dict[str, Command] = {}
# the session's scratch folder: under pytest's basetemp (kept like tmp_path, so a failed
# command's output can be read), else a temporary folder removed by `stop`
_ROOT_DIR: list[tuple[Path, bool]] = []
_RUNNING: list[subprocess.Popen] = []
_STOPPED = threading.Event()
_LOCK = threading.Lock()  # orders a command's start against stop()
_THREADS: list[threading.Thread] = []


def _kill(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # the command and any processes it started
    except ProcessLookupError:
        pass


def _scratch() -> Path:
    if not _ROOT_DIR:
        _ROOT_DIR.append((Path(tempfile.mkdtemp(prefix="certgym-tests-")), True))
    return _ROOT_DIR[0][0]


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
        try:
            with _LOCK:
                if _STOPPED.is_set():
                    raise RuntimeError(f"{self.name}: the session ended before it ran")
                d = _scratch() / self.name
                d.mkdir()
                proc = subprocess.Popen(
                    self.argv(d),
                    cwd=ROOT,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                    env={**os.environ, **self.env},
                    start_new_session=True,
                )
                _RUNNING.append(proc)
            try:
                stdout, stderr = proc.communicate(timeout=self.timeout)
            except subprocess.TimeoutExpired:
                _kill(proc)
                proc.wait()
                raise
            finally:
                with _LOCK:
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


def start(items, root: Path | None = None) -> None:
    """Run, one after another in a background thread, the commands of the chosen tests (in
    the tests' order), each in a folder under `root`."""
    if root is not None and not _ROOT_DIR:
        _ROOT_DIR.append((root, False))
    todo = []
    for item in items:
        cmd = getattr(getattr(item, "function", None), "_background", None)
        if cmd is not None and not cmd._started:  # (set below: each command once)
            cmd._started = True
            todo.append(cmd)
    if todo:
        t = threading.Thread(target=lambda: [c._run() for c in todo], daemon=True)
        _THREADS.append(t)
        t.start()


def stop() -> None:
    """Kill a command still running (an interrupted session), with any process it started, and
    remove a temporary scratch folder."""
    _STOPPED.set()
    with _LOCK:
        procs = list(_RUNNING)
    for proc in procs:
        _kill(proc)
    for t in _THREADS:
        t.join(timeout=60)
    if _ROOT_DIR and _ROOT_DIR[0][1]:
        shutil.rmtree(_ROOT_DIR[0][0], ignore_errors=True)


__all__ = ["Command", "start", "stop"]
