"""Closed-loop reachability: sound on the real closed loop, tight mode and partitions never
looser, slackness and properties as defined, and bad input named."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

from certgym.envs import make_env
from certgym.policy import policy_kwargs
from certgym.reach import ReachConfig, partition_box, reach, slackness
from certgym.scene import make_scene

warnings.filterwarnings("ignore", category=UserWarning)
d2r = math.radians

BOXES = {
    "pendulum": [[d2r(30), d2r(45)], [-0.2, 0.2]],
    "cartpole": [[-0.1, 0.1], [-0.1, 0.1], [-0.06, 0.06], [-0.1, 0.1]],
    "acrobot": [[d2r(40), d2r(50)], [d2r(5), d2r(13)], [-0.1, 0.1], [0.0, 0.0]],
}
SIZE = 10


def tiny_policy(name, seed=0, sharpen=4.0):
    """A small SB3 policy with random, sharpened weights, so its action changes inside the
    boxes (and discrete actions are sometimes undecided)."""
    env = make_env(name, image_size=SIZE)
    model = PPO(
        "MlpPolicy",
        env,
        policy_kwargs=policy_kwargs("tiny", center=env),
        device="cpu",
        seed=seed,
        n_steps=64,
    )
    with torch.no_grad():
        for p in model.policy.mlp_extractor.policy_net.parameters():
            p.mul_(sharpen)
        for p in model.policy.action_net.parameters():
            p.mul_(sharpen)
    return model


@pytest.fixture(scope="module", params=sorted(BOXES))
def case(request):
    name = request.param
    return name, tiny_policy(name), make_scene(name, SIZE)


def _widths(r):
    return r.boxes[..., 1] - r.boxes[..., 0]


def test_sound_in_both_modes_and_tight_never_looser(case):
    name, model, scene = case
    runs = {}
    for mode in ("tight", "paper"):
        r = reach(
            model,
            scene,
            3,
            BOXES[name],
            config=ReachConfig(mode=mode, n_samples=2000, progress=False),
        )
        assert r.escapes == 0, f"{mode}: {r.escapes} sampled trajectories escape"
        assert r.n_samples == 2000
        runs[mode] = r
    assert (_widths(runs["tight"]) <= _widths(runs["paper"]) + 1e-9).all()
    # the samples include every corner of the initial box
    x0 = runs["tight"].samples[0]
    lo, hi = np.asarray(BOXES[name]).T
    live = hi > lo
    corners = np.where((x0[:, live] == lo[live]) | (x0[:, live] == hi[live]), 1, 0).all(1)
    assert corners.sum() >= 2 ** int(live.sum())


def test_partitions_sound_and_never_looser(case):
    name, model, scene = case
    whole = reach(model, scene, 3, BOXES[name], config=ReachConfig(n_samples=500, progress=False))
    for partition, k in (("uniform", 4), ("refine", 3)):
        r = reach(
            model,
            scene,
            3,
            BOXES[name],
            config=ReachConfig(partitions=k, partition=partition, n_samples=2000, progress=False),
        )
        assert r.escapes == 0
        assert r.partitions == k and r.cells_initial.shape[0] == k
        assert (r.boxes[..., 0] >= whole.boxes[..., 0] - 1e-9).all()
        assert (r.boxes[..., 1] <= whole.boxes[..., 1] + 1e-9).all()
        # every cell's own boxes contain the trajectories that start in that cell
        x0 = r.samples[0]
        checked = 0
        for c in range(k):
            lo, hi = r.cells_initial[c, :, 0], r.cells_initial[c, :, 1]
            inside = ((x0 >= lo) & (x0 <= hi)).all(1)
            traj = r.samples[:, inside]  # (T + 1, n, n_x)
            b = r.cell_boxes[:, c]
            assert (traj >= b[:, None, :, 0] - 1e-9).all() and (
                traj <= b[:, None, :, 1] + 1e-9
            ).all()
            checked += int(inside.sum())
        assert checked >= x0.shape[0]


def test_nuisance_and_alpha_crown_sound():
    name = "cartpole"
    model = tiny_policy(name, seed=3)
    scene = make_scene(name, SIZE)
    nuis = {"camera_dx": (-0.5, 0.5), "camera_rot": (-0.02, 0.02), "brightness": (-0.03, 0.03)}
    r = reach(
        model,
        scene,
        2,
        BOXES[name],
        nuisance=nuis,
        config=ReachConfig(alpha=True, n_samples=1000, progress=False),
    )
    assert r.escapes == 0
    assert r.nuisance == {k: list(v) for k, v in nuis.items()}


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


def test_result_is_json_serialisable(case):
    name, model, scene = case
    r = reach(model, scene, 2, BOXES[name], config=ReachConfig(n_samples=300, progress=False))
    rec = json.loads(json.dumps(r.to_json()))
    assert len(rec["slackness_upper"]) == 3 and len(rec["width_ratio"]) == 3
    assert rec["boxes"] == r.boxes.tolist()


def test_properties_verified_violated_unknown():
    name = "pendulum"
    model = tiny_policy(name)
    scene = make_scene(name, SIZE)
    r = reach(
        model,
        scene,
        2,
        BOXES[name],
        config=ReachConfig(n_samples=300, progress=False),
        properties={"theta": (0.3, 1.2), "theta_dot": (-0.3, 0.3)},
    )
    status = {p["variable"]: p for p in r.properties}
    # theta: the boxes stay inside [0.3, 1.2] for two steps (the box grows by under 0.1)
    assert status["theta"]["status"] == "verified"
    # theta_dot: gravity alone adds about 15 sin(0.6) 0.05 = 0.4 rad/s in one step
    assert status["theta_dot"]["status"] == "violated"
    assert abs(status["theta_dot"]["counterexample"]["value"]) > 0.3
    # a property the boxes break but no sample does is "unknown"
    hi = float(r.samples[:, :, 0].max())
    r = reach(
        model,
        scene,
        2,
        BOXES[name],
        config=ReachConfig(n_samples=300, progress=False),
        properties={"theta": (0.0, hi + 1e-12)},
    )
    assert r.properties[0]["status"] == "unknown"
    # a property the initial box itself breaks is never "verified"
    r = reach(
        model,
        scene,
        1,
        BOXES[name],
        config=ReachConfig(n_samples=50, progress=False),
        properties={"theta": (d2r(40), 10.0)},
    )
    assert (
        r.properties[0]["status"] == "violated" and r.properties[0]["counterexample"]["step"] == 0
    )


def test_random_torch_policy_is_accepted():
    name = "acrobot"
    env = make_env(name, image_size=SIZE)
    torch.manual_seed(0)
    actor = torch.nn.Sequential(
        torch.nn.Linear(env.observation_space.shape[0], 8), torch.nn.ReLU(), torch.nn.Linear(8, 3)
    )
    r = reach(
        actor,
        make_scene(name, SIZE),
        2,
        BOXES[name],
        action="discrete",
        config=ReachConfig(n_samples=500, progress=False),
    )
    assert r.escapes == 0


def test_partition_box_covers_the_box():
    lo, hi = np.array([0.0, 1.0, 2.0]), np.array([1.0, 1.0, 4.0])
    clo, chi = partition_box(lo, hi, 6)
    assert clo.shape[0] <= 6 and (chi[:, 1] == 1.0).all()
    vol = np.prod(np.where(chi > clo, chi - clo, 1.0), 1).sum()
    assert abs(vol - 2.0) < 1e-12


def test_bad_input_is_named():
    model = tiny_policy("pendulum")
    scene = make_scene("pendulum", SIZE)
    with pytest.raises(ValueError, match="horizon must be an integer >= 1, got 0"):
        reach(model, scene, 0, BOXES["pendulum"])
    with pytest.raises(ValueError, match=r"inverted interval for dimension 0 \('theta'\)"):
        reach(model, scene, 2, [[0.5, 0.4], [0.0, 0.0]])
    with pytest.raises(ValueError, match="initial box must be"):
        reach(model, scene, 2, [[0.5, 0.6]])
    with pytest.raises(ValueError, match="unknown mode 'loose'"):
        reach(model, scene, 2, BOXES["pendulum"], config=ReachConfig(mode="loose"))
    with pytest.raises(
        ValueError, match="takes observations of 301 features but Pendulum-v1 at 12 px"
    ):
        reach(model, make_scene("pendulum", 12), 2, BOXES["pendulum"])
    with pytest.raises(ValueError, match="has box actions but CartPole-v1 has discrete"):
        reach(model, make_scene("cartpole", SIZE), 2, BOXES["cartpole"])
    with pytest.raises(ValueError, match="property on unknown state variable 'omega'"):
        reach(
            model,
            scene,
            1,
            BOXES["pendulum"],
            properties={"omega": (0, 1)},
            config=ReachConfig(n_samples=10, progress=False),
        )
