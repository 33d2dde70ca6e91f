"""The sampled check (`certgym.reach.check`): the real closed loop state by state, the user's
own env, and slackness."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from test_reach import BOXES, SIZE, tiny_policy

from certgym.envs import make_env
from certgym.reach import slackness
from certgym.scene import make_scene

warnings.filterwarnings("ignore", category=UserWarning)


@pytest.mark.parametrize(
    "name, nuisance, threads, fork",
    [
        ("cartpole", None, 1, True),
        ("cartpole", None, 2, True),
        ("cartpole", None, 2, False),
        ("acrobot", {"camera_dx": [-1.0, 1.0]}, 2, True),
        ("pendulum", None, 2, True),
        ("pendulum", None, 2, False),
    ],
)
def test_sampled_check_is_the_real_closed_loop_state_by_state(
    name, nuisance, threads, fork, monkeypatch
):
    """`simulate`, in chunks of 7 states, with one or two torch threads (its second group in
    a forked process, or on a thread), gives exactly what the plain closed loop gives state
    by state: the wrapper's own image of that one state (with the step's nuisance draw),
    SB3's `predict` on it, and Gymnasium's own `step` from that state (continuous actions: to
    the float32 rounding of a batched forward pass)."""
    import multiprocessing as mp

    from certgym.dynamics import get_system
    from certgym.reach import check
    from certgym.reach.step import Deployed

    monkeypatch.setattr(check, "SIM_CHUNK", 7)
    monkeypatch.setattr(check, "SIM_FORK", fork)
    if fork and not check._forkable():
        pytest.skip("no fork here (not Linux, or CUDA started)")
    started = []
    spawn = mp.context.ForkProcess.start
    monkeypatch.setattr(mp.context.ForkProcess, "start", lambda p: (started.append(1), spawn(p)))
    model = tiny_policy(name)
    env = make_env(name, image_size=SIZE, nuisance=nuisance)
    system = get_system(name)
    box = np.array(BOXES[name])
    x0 = box[:, 0] + np.random.default_rng(0).random((30, box.shape[0])) * (box[:, 1] - box[:, 0])
    T = 3
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        got = check.simulate(Deployed(model, None), system, env, x0, T, np.random.default_rng(1))
    finally:
        torch.set_num_threads(before)
    assert torch.get_num_threads() == before  # the threads' setting is given back

    rng = np.random.default_rng(1)
    names = env.scene.nuisance_names
    w_lo = np.array([env.scene.nuisance[k][0] for k in names])
    w_hi = np.array([env.scene.nuisance[k][1] for k in names])
    gym_env = make_env(name, image_size=SIZE).unwrapped
    gym_env.reset(seed=0)
    want = [x0]
    for _ in range(T):
        w = w_lo + rng.random((len(x0), len(names))) * (w_hi - w_lo) if names else None
        nxt = []
        for i, x in enumerate(want[-1]):
            obs = env.observe(x[None], None if w is None else w[i : i + 1])[0]
            action = model.predict(obs, deterministic=True)[0]
            system.set_state(gym_env, x)
            gym_env.step(action)
            nxt.append(system.get_state(gym_env))
        want.append(np.array(nxt))
    want = np.stack(want)
    assert len(started) == (threads == 2 and fork)  # (the second group's process)
    if system.action == "discrete":
        assert np.array_equal(got, want)
    else:  # SB3's float32 forward pass of a batch and of one state may round differently
        assert np.abs(got - want).max() <= 1e-6 and not np.array_equal(got[0], got[-1])


def test_the_sampled_checks_progress_line_counts_every_step(monkeypatch, capsys):
    """In a log, the check's progress line gives the time of all its steps (its clock starts
    before the first one)."""
    import time

    from certgym.dynamics import get_system
    from certgym.reach import check
    from certgym.reach.step import Deployed

    step = check._step

    def slow(*args):
        time.sleep(0.1)
        return step(*args)

    monkeypatch.setattr(check, "_step", slow)
    monkeypatch.setenv("CERTGYM_PROGRESS", "")
    name = "cartpole"
    env = make_env(name, image_size=SIZE)
    x0 = np.array(BOXES[name])[:, 0][None].repeat(4, 0)
    check.simulate(Deployed(tiny_policy(name), None), get_system(name), env, x0, 3, None, True)
    line = [t for t in capsys.readouterr().err.splitlines() if "sampled check" in t][-1]
    assert "3/3 in " in line and float(line.split(" in ")[1].split()[0]) >= 0.25


@pytest.mark.parametrize("name, kwargs", [("pendulum", {"g": 9.81}), ("cartpole", {})])
def test_sampled_check_steps_the_users_env(name, kwargs):
    """The sampled check's batch step runs the wrapper's own inner env (here one made with
    another gravity, or given a heavier pole): the same states as stepping that env one state
    at a time, which is what the check does for an env the batch step declines."""
    import dataclasses

    import gymnasium as gym

    from certgym.dynamics import get_system
    from certgym.reach import check
    from certgym.reach.step import Deployed
    from certgym.wrappers import EntityLayerObservation

    system = get_system(name)
    inner = gym.make(system.gym_id, **kwargs)
    if name == "cartpole":
        u = inner.unwrapped
        u.masspole = 0.3
        u.total_mass, u.polemass_length = u.masspole + u.masscart, u.masspole * u.length
    velocities = ("theta_dot",) if name == "pendulum" else ("x_dot", "theta_dot")
    env = EntityLayerObservation(inner, make_scene(name, SIZE), velocities=velocities)
    pol = Deployed(tiny_policy(name), None)
    box = np.array(BOXES[name])
    x0 = box[:, 0] + np.random.default_rng(0).random((40, box.shape[0])) * (box[:, 1] - box[:, 0])
    got = check.simulate(pol, system, env, x0, 4, np.random.default_rng(1))
    one = dataclasses.replace(system, step_batch=None)
    want = check.simulate(pol, one, env, x0, 4, np.random.default_rng(1))
    tol = 0.0 if name == "pendulum" else 1e-12  # (CartPole: Gymnasium's vectorised env)
    assert np.abs(got - want).max() <= tol


def test_slackness_on_a_hand_built_case():
    """Two steps of a 2-variable system with three samples, worked out by hand."""
    boxes = np.array([[[0.0, 1.0], [0.0, 2.0]], [[-1.0, 3.0], [0.0, 1.0]]])
    samples = np.array(
        [
            [[0.2, 0.5], [0.9, 1.0], [0.5, 1.9]],
            [[0.0, 0.5], [2.0, 0.5], [1.0, 0.25]],
        ]
    )
    up, lo, ratio = slackness(boxes, samples)
    # step 0: min(1 - x) = 0.1, min(2 - y) = 0.1; min(x - 0) = 0.2, min(y - 0) = 0.5
    assert up[0] == pytest.approx(0.2) and lo[0] == pytest.approx(0.7)
    # step 1: min(3 - x) = 1, min(1 - y) = 0.5; min(x + 1) = 1, min(y) = 0.25
    assert up[1] == pytest.approx(1.5) and lo[1] == pytest.approx(1.25)
    assert ratio[1] == [pytest.approx(4.0 / 2.0), pytest.approx(1.0 / 0.25)]


def test_slackness_of_an_arc_in_its_frame():
    """An arc [3.0, 3.4] (it passes pi) against wrapped samples 3.1 and -3.0 (= 3.283)."""
    boxes = np.array([[[3.0, 3.4]]])
    samples = np.array([[[3.1], [-3.0]]])
    up, lo, ratio = slackness(boxes, samples, wrapped=(0,))
    assert up[0] == pytest.approx(3.4 - (2 * math.pi - 3.0))
    assert lo[0] == pytest.approx(0.1)


def test_a_replica_of_the_deployed_policy_acts_alike_on_its_own_policy():
    """`Deployed.replica` gives another thread an SB3 policy of its own (SB3's `predict`
    keeps its distribution on the policy) that takes the same actions; a torch module, which
    keeps nothing, is shared."""
    from certgym.reach.step import Deployed

    model = tiny_policy("cartpole")
    pol = Deployed(model, None)
    twin = pol.replica()
    assert twin._model is not pol._model and twin._model is not model.policy
    assert twin.module is pol.module  # CROWN's module is not called by `act`
    env = make_env("cartpole", image_size=SIZE)
    box = np.array(BOXES["cartpole"])
    x = box[:, 0] + np.random.default_rng(3).random((64, 4)) * (box[:, 1] - box[:, 0])
    obs = env.observe(x)
    assert np.array_equal(twin.act(obs), model.predict(obs, deterministic=True)[0])
    net = Deployed(pol.module, "discrete")
    assert net.replica() is net


@pytest.mark.parametrize("name", ["cartpole", "pendulum"])
def test_the_deployed_policy_acts_as_predict_without_its_copy(name):
    """`Deployed.act` runs SB3's `predict` steps on the batch itself, without the copy that
    `obs_to_tensor` makes: the same actions, bit for bit, as `predict` (continuous ones clipped
    to the action space: the actor is scaled up so that many are); an array it would have
    to copy (read-only, not contiguous, float64, not 16-byte aligned: torch's products can
    round differently there), or a model with a predict of its own (of its class or set on
    it), goes through `predict` itself, and such a model has no replica for other threads.
    With `scratch=True`, a 64-byte aligned batch is centred in place, with the same actions."""
    import copy

    from certgym.reach import deployed
    from certgym.reach.step import Deployed

    model = tiny_policy(name)
    env = make_env(name, image_size=SIZE)
    box = np.array(BOXES[name])
    x = box[:, 0] + np.random.default_rng(5).random((300, len(box))) * (box[:, 1] - box[:, 0])
    obs = env.observe(x)
    if name == "pendulum":  # means spread about 0, many beyond the space's [-2, 2]
        policy = model.policy
        with torch.no_grad():
            policy.action_net.weight.mul_(1000.0)
            mean = policy.get_distribution(torch.from_numpy(obs)).distribution.mean
            policy.action_net.bias.sub_(mean.median())
    pol = Deployed(model, None)
    assert deployed._plain_predict(model, model.policy, obs)
    want = model.predict(obs, deterministic=True)[0]
    assert np.array_equal(pol.act(obs), want) and np.array_equal(pol.replica().act(obs), want)
    if name == "pendulum":
        assert (np.abs(want) == 2.0).any() and (np.abs(want) < 2.0).any()
    frozen = obs.copy()
    frozen.flags.writeable = False
    strided = np.repeat(obs, 2, axis=0)[::2]
    shifted = np.empty(obs.size + 1, dtype=np.float32)[1:].reshape(obs.shape)  # 4 bytes off
    shifted[:] = obs
    for other in (frozen, strided, obs.astype(np.float64), shifted):
        assert not deployed._plain_predict(model, model.policy, other)
        assert np.array_equal(pol.act(other), want)
    # scratch: a 64-byte aligned batch is centred where it lies (the actions alike); one 16
    # bytes off goes through the extractor's own array
    for off, moved in ((0, True), (4, False)):
        raw = np.empty(obs.size + 32, dtype=np.float32)
        at = (-raw.ctypes.data % 64) // 4 + off
        batch = raw[at : at + obs.size].reshape(obs.shape)
        batch[:] = obs
        assert deployed._plain_predict(model, model.policy, batch)
        assert np.array_equal(pol.act(batch, scratch=True), want)
        assert np.array_equal(batch, obs) != moved
    # an algorithm whose own predict is not SB3's is called as it is
    mine = copy.copy(model)
    mine.__class__ = type("Mine", (type(model),), {"predict": lambda self, o, **kw: (-want, None)})
    assert np.array_equal(Deployed(mine, None).act(obs), -want)
    with pytest.raises(TypeError, match="Mine has a predict of its own"):
        Deployed(mine, None).replica()  # (its policy's copy would not call it)
    set_on = copy.copy(model)
    set_on.predict = lambda o, **kw: (-want, None)
    assert np.array_equal(Deployed(set_on, None).act(obs), -want)


def test_a_policy_that_cannot_be_deep_copied_is_replicated_or_run_on_one_thread(monkeypatch):
    """gSDE keeps tensors computed from the parameters, which `copy.deepcopy` refuses: the
    replica is then rebuilt as SB3 loads a saved policy, and acts alike. With the groups on
    threads (`SIM_FORK` off), a policy that cannot be replicated at all keeps every state on
    the calling thread; forked, no replica is needed. Either way the sampled check gives the
    same states as on one thread."""
    import copy

    from stable_baselines3 import PPO

    from certgym.dynamics import get_system
    from certgym.policy import policy_kwargs
    from certgym.reach import check
    from certgym.reach.step import Deployed

    name = "pendulum"
    env = make_env(name, image_size=SIZE)
    kw = policy_kwargs("tiny", center=env)
    model = PPO("MlpPolicy", env, use_sde=True, policy_kwargs=kw, device="cpu", seed=0)
    with pytest.raises(RuntimeError):
        copy.deepcopy(model.policy)
    pol = Deployed(model, None)
    twin = pol.replica()
    box = np.array(BOXES[name])
    x0 = box[:, 0] + np.random.default_rng(0).random((40, 2)) * (box[:, 1] - box[:, 0])
    obs = env.observe(x0)
    assert np.array_equal(twin.act(obs), model.predict(obs, deterministic=True)[0])
    system = get_system(name)
    monkeypatch.setattr(check, "SIM_CHUNK", 8)
    monkeypatch.setattr(check, "SIM_FORK", False)
    calls = []

    def refuse(self):
        calls.append(1)
        raise RuntimeError("cannot replicate")

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = check.simulate(pol, system, env, x0, 3, None)
        torch.set_num_threads(2)
        two = check.simulate(pol, system, env, x0, 3, None)
        monkeypatch.setattr(Deployed, "replica", refuse)
        alone = check.simulate(pol, system, env, x0, 3, None)
        monkeypatch.setattr(check, "SIM_FORK", True)
        forked = check.simulate(pol, system, env, x0, 3, None)
    finally:
        torch.set_num_threads(before)
    assert calls == [1]  # (on threads only)
    assert np.array_equal(two, one) and np.array_equal(alone, one)
    assert np.array_equal(forked, one)


def test_a_property_on_a_wrapped_angle_reads_an_arc_past_pi_as_two_pieces():
    """The arc [2.85, 3.19] holds -3.09 (= 3.19 - 2 pi): not inside (2.8, 4.0), which was
    "verified" by comparing its ends; inside (-4, 4), which covers every angle."""
    from certgym.reach.check import properties

    boxes = np.array([[[2.9, 3.0]], [[2.85, 3.19]]])  # (T + 1, n_x, 2), theta wrapped
    samples = np.array([[[2.95]], [[3.1]]])  # (T + 1, N, n_x): no sample leaves (2.8, 4.0)
    x0 = samples[0]
    for wrapped, bounds, status in (
        ((0,), (2.8, 4.0), "unknown"),
        ((0,), (-4.0, 4.0), "verified"),
        ((), (2.8, 4.0), "verified"),  # a plain variable: [2.85, 3.19] is inside
    ):
        (rec,) = properties({"theta": bounds}, ("theta",), boxes, samples, x0, 1, wrapped)
        assert rec["status"] == status, (wrapped, bounds, rec)
    within = np.array([[[2.9, 3.0]], [[2.85, 3.1]]])  # an arc within pi compares as before
    (rec,) = properties({"theta": (2.8, 3.1)}, ("theta",), within, samples, x0, 1, (0,))
    assert rec["status"] == "verified"


def test_sets_that_samples_escape_verify_nothing():
    """A run whose own soundness check failed (escapes > 0) proves nothing: a property its
    boxes hold is "unknown" with the count, not "verified"; a sampled violation stays one."""
    from certgym.reach.check import properties

    boxes = np.array([[[0.0, 1.0]], [[0.0, 1.0]]])
    samples = np.array([[[0.5]], [[0.7]]])
    for escapes, status in ((0, "verified"), (3, "unknown")):
        (rec,) = properties({"x": (-1.0, 2.0)}, ("x",), boxes, samples, samples[0], 1, (), escapes)
        assert rec["status"] == status and rec.get("unsound") == (escapes or None), rec
    (rec,) = properties({"x": (-1.0, 0.6)}, ("x",), boxes, samples, samples[0], 1, (), 3)
    assert rec["status"] == "violated" and "unsound" not in rec


def test_refinement_scores_an_arc_past_pi_as_undecided():
    """`refine` stops once every leaf's score is 0 ("every property verified"): an arc past pi
    must score above 0 wherever `properties` leaves it undecided."""
    from certgym.reach.loop import _excess

    boxes = np.array([[[2.9, 3.0]], [[2.85, 3.19]]])
    assert _excess(boxes, {"theta": (2.8, 4.0)}, ("theta",), (0,)) > 0
    assert _excess(boxes, {"theta": (-4.0, 4.0)}, ("theta",), (0,)) == 0
    assert _excess(boxes, {"theta": (2.8, 4.0)}, ("theta",)) == 0  # a plain variable
