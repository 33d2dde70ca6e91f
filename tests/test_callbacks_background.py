"""CertCallback(background=True): verification in a worker process on a snapshot of the actor;
training does not wait, results are logged at the snapshot's step, a due run while one is in
flight is skipped and counted, failures (and a dead worker) are contained, and no process is
left behind: not after learn(), not after an exception, not after Ctrl-C."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import pytest
from stable_baselines3.common.callbacks import BaseCallback
from test_callbacks import BOX, tiny_ppo, with_capture

import certgym.callbacks.run as cert_run
from certgym import Canvas, Entity, Pose, Scene
from certgym.callbacks import CertCallback, CertError
from certgym.dynamics import get_system
from certgym.envs import make_env
from certgym.wrappers import EntityLayerObservation

warnings.filterwarnings("ignore", category=UserWarning)
pytestmark = pytest.mark.skipif(
    "fork" not in mp.get_all_start_methods(), reason="the fast tests fork the worker"
)


@pytest.fixture(autouse=True)
def _no_children_of_other_tests():
    """Processes other tests left (joblib's reusable loky workers live on for minutes) are not
    this callback's: stop them, so `active_children()` shows the callback's alone."""
    try:
        from joblib.externals.loky import get_reusable_executor
    except ImportError:
        pass
    else:
        get_reusable_executor().shutdown(wait=True)
    yield


def gone(pid: int) -> bool:
    """The process has exited (and been reaped, or is a zombie)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


class Probe(BaseCallback):
    """Before CertCallback in the list: notes (num_timesteps, in flight, worker pid) per step;
    with `wait_every`, waits for the run in flight before each due run (so none is skipped)."""

    def __init__(self, cert, wait_every=None, action=None):
        super().__init__()
        self.cert, self.wait_every, self.action = cert, wait_every, action
        self.seen, self.pids = [], set()

    def _on_step(self):
        c = self.cert
        if c._worker is not None:
            self.pids.add(c._worker.process.pid)
        self.seen.append((self.num_timesteps, c.in_flight))
        if self.wait_every and self.num_timesteps % self.wait_every == 0:
            assert c.wait(timeout=120)
        if self.action:
            self.action(self)
        return True


@pytest.fixture
def slow_reach(monkeypatch):
    """reach as it is, after a second's sleep: a forked worker inherits the patch."""
    real = cert_run.reach

    def slow(*args, **kwargs):
        time.sleep(1.0)
        return real(*args, **kwargs)

    monkeypatch.setattr(cert_run, "reach", slow)


def test_training_goes_on_while_a_run_is_in_flight(slow_reach):
    env = make_env("pendulum", image_size=10)
    model = tiny_ppo(env)
    cap = with_capture(model)
    cert = CertCallback("pendulum", 10, BOX, horizon=2, every=256, background=True)
    probe = Probe(cert)
    model.learn(total_timesteps=1024, callback=[probe, cert])
    assert model.num_timesteps == 1024
    # steps taken while a snapshot older than them was being verified
    during = [t for t, flight in probe.seen if flight is not None and t > flight]
    assert len(during) > 50
    # every due point (256, 512, 768, 1024) is a run or a skip; the last one was waited for
    assert len(cert.results) + cert.skipped == 4
    assert all(not r["failed"] and r["escapes"] == 0 for r in cert.results)
    assert all(r["timesteps"] % 256 == 0 for r in cert.results)
    assert any(r["logged_at"] > r["timesteps"] for r in cert.results)
    # logged at the snapshot's step, not at the step the result came back
    rows = cap.cert()
    assert [s for s, _ in rows] == [r["timesteps"] for r in cert.results]
    assert all(s == kv["cert/timesteps"] and kv["cert/failed"] == 0 for s, kv in rows)
    assert rows[0][1]["cert/horizon_done"] == 2 and "cert/reach" in rows[0][1]
    # no stray process
    assert mp.active_children() == []
    assert cert._worker is None and len(probe.pids) == 1
    assert all(gone(pid) for pid in probe.pids)


def test_a_due_run_while_one_is_in_flight_is_skipped_and_counted(monkeypatch):
    real = cert_run.reach

    def slow(*args, **kwargs):
        time.sleep(4.0)  # longer than the 3 x 64 steps to the next due runs
        return real(*args, **kwargs)

    monkeypatch.setattr(cert_run, "reach", slow)
    env = make_env("pendulum", image_size=10)
    model = tiny_ppo(env)
    cap = with_capture(model)
    cert = CertCallback("pendulum", 10, BOX, horizon=1, every=64, background=True, verbose=1)
    model.learn(total_timesteps=256, callback=cert)
    assert [r["timesteps"] for r in cert.results] == [64] and cert.skipped == 3
    skips = [(s, kv["cert/skipped"]) for s, kv in cap.rows if set(kv) == {"cert/skipped"}]
    assert skips == [(128, 1), (192, 2), (256, 3)]
    assert cap.cert()[0][1]["cert/skipped"] == 0  # as of its snapshot
    assert mp.active_children() == []


def test_a_failing_background_run_is_contained(monkeypatch, capsys):
    real = cert_run.reach
    calls = {"n": 0}

    def flaky(*args, **kwargs):
        calls["n"] += 1  # counted in the worker's memory
        if calls["n"] == 2:
            raise RuntimeError("injected failure in the worker")
        return real(*args, **kwargs)

    monkeypatch.setattr(cert_run, "reach", flaky)
    env = make_env("pendulum", image_size=10)
    model = tiny_ppo(env)
    cap = with_capture(model)
    cert = CertCallback(
        "pendulum", 10, BOX, horizon=2, every=128, background=True, figure=False, verbose=1
    )
    model.learn(total_timesteps=448, callback=[Probe(cert, wait_every=128), cert])
    assert model.num_timesteps == 448 and calls["n"] == 0  # the training process ran none
    assert [r["timesteps"] for r in cert.results] == [128, 256, 384] and cert.skipped == 0
    assert [r["failed"] for r in cert.results] == [False, True, False]
    assert cert.results[1]["error"] == "RuntimeError: injected failure in the worker"
    assert "flaky" in cert.results[1]["traceback"]
    assert [kv["cert/failed"] for _, kv in cap.cert()] == [0, 1, 0]
    line = "cert at 256 steps: failed: RuntimeError: injected failure in the worker"
    assert line in cap.lines and line in capsys.readouterr().err
    assert mp.active_children() == []


def test_raise_errors_in_the_background_raises_and_stops_the_worker(monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("injected failure in the worker")

    monkeypatch.setattr(cert_run, "reach", broken)
    env = make_env("pendulum", image_size=10)
    model = tiny_ppo(env)
    with_capture(model)
    cert = CertCallback(
        "pendulum", 10, BOX, horizon=1, every=64, background=True, raise_errors=True
    )
    with pytest.raises(CertError, match="at 64 steps failed: RuntimeError: injected failure"):
        model.learn(total_timesteps=256, callback=[Probe(cert, wait_every=64), cert])
    assert cert._worker is None and mp.active_children() == []


def test_a_dead_worker_is_a_failed_run_and_is_replaced(slow_reach):
    env = make_env("pendulum", image_size=10)
    model = tiny_ppo(env)
    with_capture(model)
    cert = CertCallback("pendulum", 10, BOX, horizon=1, every=128, background=True)

    def kill_first(probe):
        if probe.num_timesteps == 140:  # the run of 128 steps is in flight
            os.kill(cert._worker.process.pid, signal.SIGKILL)

    probe = Probe(cert, wait_every=128, action=kill_first)
    model.learn(total_timesteps=320, callback=[probe, cert])
    assert [r["failed"] for r in cert.results] == [True, False]
    assert "background worker stopped (exit code -9)" in cert.results[0]["error"]
    assert cert.results[1]["escapes"] == 0
    assert len(probe.pids) == 2 and all(gone(p) for p in probe.pids)
    assert mp.active_children() == []


def test_an_interrupted_learn_leaves_the_worker_to_close(slow_reach):
    env = make_env("pendulum", image_size=10)
    model = tiny_ppo(env)
    with_capture(model)
    cert = CertCallback("pendulum", 10, BOX, horizon=1, every=64, background=True)

    def interrupt(probe):
        if probe.num_timesteps == 80:
            raise KeyboardInterrupt

    probe = Probe(cert, action=interrupt)
    with pytest.raises(KeyboardInterrupt):
        model.learn(total_timesteps=10_000, callback=[probe, cert])
    # SB3 skips _on_training_end: close() (or the interpreter's exit) stops the worker
    assert cert.in_flight == 64 and len(mp.active_children()) == 1
    (pid,) = probe.pids  # it runs at a lower priority than training
    assert os.getpriority(os.PRIO_PROCESS, pid) == min(os.getpriority(os.PRIO_PROCESS, 0) + 10, 19)
    cert.close()
    cert.close()  # idempotent
    assert mp.active_children() == [] and all(gone(p) for p in probe.pids)


def test_a_worker_closed_during_training_is_started_again(slow_reach):
    env = make_env("pendulum", image_size=10)
    model = tiny_ppo(env)
    with_capture(model)
    cert = CertCallback("pendulum", 10, BOX, horizon=1, every=128, background=True)

    def close_early(probe):
        if probe.num_timesteps == 140:
            cert.close()  # the run of 128 steps is abandoned

    probe = Probe(cert, action=close_early)
    model.learn(total_timesteps=320, callback=[probe, cert])
    assert [r["timesteps"] for r in cert.results] == [256] and not cert.results[0]["failed"]
    assert len(probe.pids) == 2 and mp.active_children() == []


def test_spawn_needs_a_picklable_scene():
    sprite = Canvas(2, 2).rect(0, 0, 1, 1, (0.0, 0.0, 1.0)).sprite()
    scene = Scene(
        size=10,
        state_names=("theta", "theta_dot"),
        entities=[
            Entity(
                "dot",
                sprite,
                (0.5, 0.5),
                lambda theta: Pose(tx=5.0 + theta, ty=5.0),
                inputs=("theta",),
            )
        ],
    )
    env = EntityLayerObservation(make_env("pendulum", 10).env, scene, velocities=("theta_dot",))
    model = tiny_ppo(env)
    with_capture(model)
    cert = CertCallback(
        scene=scene,
        system=get_system("pendulum"),
        env=env,
        initial_box=BOX,
        background=True,
        start_method="spawn",
    )
    with pytest.raises(TypeError, match="start_method='spawn' pickles the scene"):
        model.learn(total_timesteps=64, callback=cert)


@pytest.mark.slow
def test_spawn_rebuilds_a_builtin_env_in_the_worker():
    env = make_env("pendulum", image_size=10)
    model = tiny_ppo(env)
    with_capture(model)
    cert = CertCallback(
        "pendulum", 10, BOX, horizon=1, every=64, background=True, start_method="spawn"
    )
    model.learn(total_timesteps=128, callback=cert)
    assert cert.results and not any(r["failed"] for r in cert.results)
    assert mp.active_children() == []


@pytest.mark.slow
def test_ctrl_c_stops_the_worker(tmp_path):
    """A real SIGINT to the training's process group: the worker ignores it, the training
    process dies of KeyboardInterrupt, and its exit stops the worker."""
    script = tmp_path / "train.py"
    script.write_text(
        textwrap.dedent(
            f"""
            import sys, time, warnings
            warnings.filterwarnings("ignore")
            sys.path.insert(0, {str(Path(__file__).parent)!r})
            from stable_baselines3.common.callbacks import BaseCallback
            from test_callbacks import BOX, tiny_ppo, with_capture
            import certgym.callbacks.run as cert_run
            from certgym.callbacks import CertCallback
            from certgym.envs import make_env

            real = cert_run.reach
            def slow(*args, **kwargs):
                time.sleep(60)
                return real(*args, **kwargs)
            cert_run.reach = slow
            model = tiny_ppo(make_env("pendulum", image_size=10))
            with_capture(model)
            cert = CertCallback("pendulum", 10, BOX, horizon=1, every=64, background=True)

            class Announce(BaseCallback):
                said = False
                def _on_step(self):
                    if cert.in_flight is not None and not self.said:
                        print("WORKER", cert._worker.process.pid, flush=True)
                        self.said = True
                    return True

            model.learn(10**7, callback=[cert, Announce()])
            """
        )
    )
    proc = subprocess.Popen(
        [sys.executable, str(script)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("WORKER"), proc.stderr.read()
        pid = int(line.split()[1])
        time.sleep(0.5)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "KeyboardInterrupt" in err
    deadline = time.time() + 10
    while not gone(pid) and time.time() < deadline:
        time.sleep(0.1)
    assert gone(pid)
