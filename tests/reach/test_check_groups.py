"""The sampled check's groups of trajectories (`certgym.reach.check.simulate` on several torch
threads): on threads of this process and in forked processes, their errors, Ctrl-C, a child
that dies, and what keeps every state on one thread."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from test_reach import BOXES, SIZE, tiny_policy

from certgym.envs import make_env

warnings.filterwarnings("ignore", category=UserWarning)


@pytest.mark.parametrize("failing", [12, 18])
def test_a_failing_group_of_the_sampled_check_raises_its_error(failing, monkeypatch):
    """On two threads of this process (`SIM_FORK` off) the check runs two groups of
    trajectories (12 states on this thread, 18 on the pool's); when one group's step fails,
    `simulate` raises that error, the other group stops at its next step (here both groups
    are in their first step when it fails, the other is let through that step only once the
    failure has happened, and does no second one), and torch's threads are given back."""
    import dataclasses
    import threading
    import time

    from certgym.dynamics import get_system
    from certgym.reach import check
    from certgym.reach.step import Deployed

    monkeypatch.setattr(check, "SIM_CHUNK", 7)
    monkeypatch.setattr(check, "SIM_FORK", False)  # (the groups on threads)
    name = "cartpole"
    env = make_env(name, image_size=SIZE)
    system = get_system(name)
    calls = []
    failed = threading.Event()

    def step_batch(env, x, actions):
        calls.append(len(x))
        if len(x) == failing:  # once the other group is in its first step too
            deadline = time.monotonic() + 30
            while 30 - failing not in calls and time.monotonic() < deadline:
                time.sleep(0.005)
            failed.set()
            raise ValueError(f"step failed on {failing} states")
        assert failed.wait(timeout=30)
        time.sleep(0.3)  # (time for `simulate` to see the failure)
        return system.step_batch(env, x, actions)

    broken = dataclasses.replace(system, step_batch=step_batch)
    box = np.array(BOXES[name])
    x0 = box[:, 0] + np.random.default_rng(0).random((30, 4)) * (box[:, 1] - box[:, 0])
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with pytest.raises(ValueError, match=f"step failed on {failing} states"):
            check.simulate(Deployed(tiny_policy(name), None), broken, env, x0, 5, None, show=True)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    other = 30 - failing
    assert calls.count(other) == 1 and calls.count(failing) == 1


def test_ctrl_c_while_the_sampled_check_waits_for_a_group_stops_it(monkeypatch):
    """On threads (`SIM_FORK` off): Ctrl-C on the calling thread after its own group is done,
    while it waits for the pool's (slow) group, stops that group at its next step: `simulate` raises
    KeyboardInterrupt without running the rest of its steps."""
    import dataclasses
    import os
    import signal
    import threading
    import time

    from certgym.dynamics import get_system
    from certgym.reach import check
    from certgym.reach.step import Deployed

    monkeypatch.setattr(check, "SIM_CHUNK", 7)
    monkeypatch.setattr(check, "SIM_FORK", False)  # (the groups on threads)
    name = "cartpole"
    env = make_env(name, image_size=SIZE)
    system = get_system(name)
    calls, fired = [], []

    def step_batch(env, x, actions):
        calls.append(len(x))
        if len(x) == 18 and calls.count(18) >= 5:  # the pool's group, held in its 5th step
            deadline = time.monotonic() + 30  # until the signal is sent (not by the load)
            while not fired and time.monotonic() < deadline:
                time.sleep(0.005)
            time.sleep(0.2)  # (time for the calling thread to take the signal)
        return system.step_batch(env, x, actions)

    def fire():  # a real SIGINT once this thread's group has done all 20 steps
        while calls.count(12) < 20:
            time.sleep(0.005)
        time.sleep(0.02)
        fired.append(calls.count(18))
        os.kill(os.getpid(), signal.SIGINT)

    broken = dataclasses.replace(system, step_batch=step_batch)
    box = np.array(BOXES[name])
    x0 = box[:, 0] + np.random.default_rng(0).random((30, 4)) * (box[:, 1] - box[:, 0])
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    threading.Thread(target=fire, daemon=True).start()
    try:
        with pytest.raises(KeyboardInterrupt):
            check.simulate(Deployed(tiny_policy(name), None), broken, env, x0, 20, None)
    finally:
        torch.set_num_threads(before)
    assert fired == [5]  # the pool's group was still running...
    assert calls.count(18) <= 6  # ...and did at most the step after the one it was in


@pytest.fixture
def two_threads():
    """Two torch threads for the test (simulate's group count), then the setting given back."""
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def _two_groups(monkeypatch, step_batch):
    """CartPole with `step_batch` as its batched step, 30 states in chunks of 7 on two torch
    threads: 12 states in this process's group, 18 in the forked child's."""
    import dataclasses

    from certgym.dynamics import get_system
    from certgym.reach import check

    monkeypatch.setattr(check, "SIM_CHUNK", 7)
    monkeypatch.setattr(check, "SIM_FORK", True)
    system = get_system("cartpole")
    box = np.array(BOXES["cartpole"])
    x0 = box[:, 0] + np.random.default_rng(0).random((30, 4)) * (box[:, 1] - box[:, 0])
    broken = dataclasses.replace(
        system, step_batch=lambda env, x, a: step_batch(system.step_batch, env, x, a)
    )
    return broken, x0


@pytest.mark.parametrize("failing", [12, 18])
def test_a_failing_forked_group_raises_its_error_here(failing, monkeypatch, two_threads):
    """With the second group in a forked process: an error in either group's step is raised
    by `simulate` (one from the child with the child's traceback as its cause, as soon as
    this process's group takes its next step; this group, whose own steps are slowed, does
    not run all 20), and no child is left running."""
    import multiprocessing as mp
    import time

    from certgym.reach import check
    from certgym.reach.step import Deployed

    mine = []

    def step_batch(step, env, x, actions):
        if len(x) == failing:
            raise ValueError(f"step failed on {failing} states")
        if len(x) == 12:
            mine.append(1)
            time.sleep(0.05)  # (time for the child to fail and send its error)
        return step(env, x, actions)

    broken, x0 = _two_groups(monkeypatch, step_batch)
    env = make_env("cartpole", image_size=SIZE)
    with pytest.raises(ValueError, match=f"step failed on {failing} states") as err:
        check.simulate(Deployed(tiny_policy("cartpole"), None), broken, env, x0, 20, None)
    if failing == 18:
        assert "in the sampled check's forked process" in str(err.value.__cause__)
        assert "step failed on 18 states" in str(err.value.__cause__)
        assert 1 <= len(mine) < 20
    assert not mp.active_children()


def test_ctrl_c_while_the_sampled_check_waits_for_its_forked_group_stops_it(
    monkeypatch, two_threads
):
    """Ctrl-C once this process's group is done, while it waits for the (slow) forked one:
    `simulate` raises KeyboardInterrupt at once and terminates the child (which does not keep
    a SIGTERM handler of this process's)."""
    import multiprocessing as mp
    import os
    import signal
    import threading
    import time

    from certgym.reach import check
    from certgym.reach.step import Deployed

    mine = []

    def step_batch(step, env, x, actions):
        if len(x) == 18:
            time.sleep(60)  # the child's group, which would take minutes
        else:
            mine.append(1)
        return step(env, x, actions)

    def fire():
        while len(mine) < 3:
            time.sleep(0.005)
        time.sleep(0.2)
        os.kill(os.getpid(), signal.SIGINT)

    broken, x0 = _two_groups(monkeypatch, step_batch)
    assert check._forkable()
    env = make_env("cartpole", image_size=SIZE)
    # a handler of this process's own for SIGTERM (a training script's graceful shutdown),
    # which the child must not keep: it would not stop when terminated
    before = signal.signal(signal.SIGTERM, lambda *a: None)
    threading.Thread(target=fire, daemon=True).start()
    t = time.monotonic()
    try:
        with pytest.raises(KeyboardInterrupt):
            check.simulate(Deployed(tiny_policy("cartpole"), None), broken, env, x0, 3, None)
    finally:
        signal.signal(signal.SIGTERM, before)
    assert time.monotonic() - t < 30 and len(mine) == 3
    assert not mp.active_children()


def test_a_forked_group_that_dies_is_run_again_here(monkeypatch, two_threads):
    """A child that exits without a result (here at once, with exit code 3) has its group
    run in this process, with a warning naming the exit code: the same trajectories."""
    import os

    from certgym.reach import check
    from certgym.reach.step import Deployed

    broken, x0 = _two_groups(monkeypatch, lambda step, env, x, a: step(env, x, a))
    env = make_env("cartpole", image_size=SIZE)
    pol = Deployed(tiny_policy("cartpole"), None)
    want = check.simulate(pol, broken, env, x0, 4, None)
    monkeypatch.setattr(check, "_sim_child", lambda roll, k, conn: os._exit(3))
    with pytest.warns(RuntimeWarning, match="exit code 3"):
        got = check.simulate(pol, broken, env, x0, 4, None)
    assert np.array_equal(got, want)


def _cartpole(n: int):
    """A tiny CartPole policy, its env, its System and n states from the test box."""
    from certgym.dynamics import get_system

    box = np.array(BOXES["cartpole"])
    x0 = box[:, 0] + np.random.default_rng(0).random((n, 4)) * (box[:, 1] - box[:, 0])
    return (
        tiny_policy("cartpole"),
        make_env("cartpole", image_size=SIZE),
        get_system("cartpole"),
        x0,
    )


class _Unloadable(Exception):
    """An error that pickles but does not unpickle (its __init__ takes two arguments)."""

    def __init__(self, a, b):
        super().__init__(f"{a} and {b}")


def test_a_forked_error_that_does_not_unpickle_is_still_named(monkeypatch, two_threads):
    """The child's error is raised here even when its pickle does not load: as a RuntimeError
    with its type and message, and the child's traceback as its cause."""
    from certgym.reach import check
    from certgym.reach.step import Deployed

    def step_batch(step, env, x, actions):
        if len(x) == 18:
            raise _Unloadable("left", "right")
        return step(env, x, actions)

    broken, x0 = _two_groups(monkeypatch, step_batch)
    env = make_env("cartpole", image_size=SIZE)
    with pytest.raises(RuntimeError, match="_Unloadable: left and right") as err:
        check.simulate(Deployed(tiny_policy("cartpole"), None), broken, env, x0, 3, None)
    assert "raise _Unloadable" in str(err.value.__cause__)


def test_with_three_groups_the_first_childs_error_comes_at_once(monkeypatch):
    """Three groups, two children: while this process waits and child 1 is held in its step,
    child 2's error is raised at once (not after child 1's group), and both are stopped."""
    import multiprocessing as mp
    import time

    from certgym.reach import check
    from certgym.reach.step import Deployed

    def step_batch(step, env, x, actions):
        if len(x) == 6:  # (child 1: states 12 to 17)
            time.sleep(60)
        if len(x) == 12 and x[0, 0] > 40:  # (child 2: states 18 to 29, the carts at x = 50)
            raise ValueError("child 2 failed")
        return step(env, x, actions)

    broken, x0 = _two_groups(monkeypatch, step_batch)
    x0[18:, 0] += 50.0
    env = make_env("cartpole", image_size=SIZE)
    before = torch.get_num_threads()
    torch.set_num_threads(3)
    t = time.monotonic()
    try:
        with pytest.raises(ValueError, match="child 2 failed"):
            check.simulate(Deployed(tiny_policy("cartpole"), None), broken, env, x0, 3, None)
    finally:
        torch.set_num_threads(before)
    assert time.monotonic() - t < 30
    assert not mp.active_children()


def test_forked_results_larger_than_a_pipe_buffer_and_what_stays_on_one_thread(
    monkeypatch, two_threads
):
    """2000 trajectories (the child's 1000 are about 130 kB, twice a pipe's buffer) come back
    whole: the same states as on one thread, and `simulate` kills the child, which has nothing
    left to do (one held up on its way out would stay), without waiting for its exit. An env that
    cannot be copied (the user's own, which may hold a connection) or a model with a predict
    of its own keeps every state in this process: no fork."""
    import copy
    import multiprocessing as mp
    import signal
    import time

    from certgym.reach import check
    from certgym.reach.step import Deployed

    monkeypatch.setattr(check, "SIM_FORK", True)
    started = []
    spawn = mp.context.ForkProcess.start
    monkeypatch.setattr(mp.context.ForkProcess, "start", lambda p: (started.append(p), spawn(p)))
    child = check._sim_child

    def lingering(*args):  # a child held up after its trajectories (as by a thread of the
        child(*args)  # user's code that its exit waits for), deaf to SIGTERM
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        time.sleep(60.0)

    joined = []
    join = mp.context.ForkProcess.join
    monkeypatch.setattr(
        mp.context.ForkProcess, "join", lambda p, *a: (joined.append(p), join(p, *a))[1]
    )
    monkeypatch.setattr(check, "_sim_child", lingering)
    model, env, system, x0 = _cartpole(2000)
    t = time.monotonic()
    got = check.simulate(Deployed(model, None), system, env, x0, 3, None)
    # simulate killed the child and did not wait for its exit
    (proc,) = started
    assert not joined
    proc.join(30)
    assert time.monotonic() - t < 45 and proc.exitcode == -signal.SIGKILL
    assert not mp.active_children()
    monkeypatch.setattr(check, "_sim_child", child)
    mine = copy.copy(model)
    mine.predict = lambda o, **kw: model.predict(o, deterministic=True)
    own = check.simulate(Deployed(mine, None), system, env, x0, 3, None)
    monkeypatch.setattr(check, "_live_env", lambda wrapper: wrapper.unwrapped)
    users = check.simulate(Deployed(model, None), system, env, x0, 3, None)
    assert len(started) == 1
    torch.set_num_threads(1)
    one = check.simulate(Deployed(model, None), system, env, x0, 3, None)
    assert np.array_equal(got, one) and np.array_equal(own, one) and np.array_equal(users, one)


def test_a_daemonic_process_runs_the_check_on_threads(two_threads):
    """In a daemonic process (a multiprocessing pool's worker), which may not have children,
    the check runs its groups on threads: the same states as here."""
    import multiprocessing as mp

    from certgym.reach import check
    from certgym.reach.step import Deployed

    model, env, system, x0 = _cartpole(600)
    want = check.simulate(Deployed(model, None), system, env, x0, 3, None)
    ctx = mp.get_context("fork")
    ours, theirs = ctx.Pipe(duplex=False)

    def run():
        assert not check._forkable()
        theirs.send(check.simulate(Deployed(model, None), system, env, x0, 3, None))

    proc = ctx.Process(target=run, daemon=True)
    proc.start()
    theirs.close()
    got = ours.recv() if ours.poll(120) else None
    proc.join(10)
    assert proc.exitcode == 0 and np.array_equal(got, want)
