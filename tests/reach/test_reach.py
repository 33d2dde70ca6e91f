"""Closed-loop reachability: sound on the real closed loop in every mode (splitting, merging,
periodic angles, symbolic bounds), never looser than the single box, and the result as
documented."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import torch
from helpers import assert_sound, exact_forward
from stable_baselines3 import PPO

from certgym.envs import make_env
from certgym.policy import policy_kwargs
from certgym.reach import ReachConfig, reach
from certgym.scene import make_scene

warnings.filterwarnings("ignore", category=UserWarning)
d2r = math.radians

BOXES = {
    "pendulum": [[d2r(30), d2r(45)], [-0.2, 0.2]],
    "cartpole": [[-0.1, 0.1], [-0.1, 0.1], [-0.06, 0.06], [-0.1, 0.1]],
    "acrobot": [[d2r(40), d2r(50)], [d2r(5), d2r(13)], [-0.1, 0.1], [0.0, 0.0]],
}
SIZE = 10
SINGLE = dict(mode="tight", max_cells=1, split_depth=0)  # today's single-box reach


def tiny_policy(name, seed=0, sharpen=4.0, preset="tiny"):
    """A small SB3 policy (or another preset's) with random, sharpened weights, so its action
    changes inside the boxes (and discrete actions are often undecided)."""
    env = make_env(name, image_size=SIZE)
    model = PPO(
        "MlpPolicy",
        env,
        policy_kwargs=policy_kwargs(preset, center=env),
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


def _cfg(**kw):
    return ReachConfig(progress=False, **{"n_samples": 2000, **kw})


def _inside(inner, outer, tol=0.0):
    return bool(
        (inner[..., 0] >= outer[..., 0] - tol).all()
        and (inner[..., 1] <= outer[..., 1] + tol).all()
    )


def test_every_mode_sound_and_never_looser_than_the_single_box(case):
    """Splitting, merging (a budget of 6 cells forces merges) and the symbolic mode: 0 of 2000
    sampled trajectories leave every cell of a step, and each step's union box lies inside
    the single-box reach."""
    name, model, scene = case
    single = reach(model, scene, 3, BOXES[name], config=_cfg(n_samples=300, **SINGLE))
    assert single.escapes == 0
    for mode in ("symbolic", "tight", "paper"):
        r = reach(model, scene, 3, BOXES[name], config=_cfg(mode=mode, max_cells=6, split_depth=2))
        assert r.escapes == 0, f"{mode}: {r.escapes} sampled trajectories escape"
        assert max(r.cells_per_step) <= 6
        if mode != "paper":
            assert _inside(r.boxes, single.boxes), f"{mode} looser than the single box"
        # the union box holds every cell
        for t, cb in enumerate(r.cell_boxes):
            assert cb.shape[1:] == (len(scene.state_names), 2)
            if not r.wrapped:
                assert _inside(cb, r.boxes[t][None])


def test_splitting_is_used_and_merges_are_reported():
    name = "cartpole"
    model, scene = tiny_policy(name, seed=1), make_scene(name, SIZE)
    r = reach(model, scene, 3, BOXES[name], config=_cfg(max_cells=4, split_depth=6))
    assert r.escapes == 0
    assert sum(r.splits) > 0 and sum(r.merges) > 0
    assert len(r.splits) == len(r.merges) == r.horizon_done == 3
    assert r.cells_per_step[0] == 1 and max(r.cells_per_step) <= 4


def test_symbolic_never_looser_than_tight_single_box_on_pendulum():
    """The symbolic mode keeps Pendulum's state linear in the initial angle: tighter boxes
    than the single tight box at every step."""
    name = "pendulum"
    model, scene = tiny_policy(name), make_scene(name, SIZE)
    single = reach(model, scene, 4, BOXES[name], config=_cfg(n_samples=500, **SINGLE))
    sym = reach(
        model, scene, 4, BOXES[name], config=_cfg(mode="symbolic", max_cells=1, split_depth=0)
    )
    assert sym.escapes == 0
    assert _inside(sym.boxes, single.boxes)
    w_sym = sym.boxes[-1, :, 1] - sym.boxes[-1, :, 0]
    w_single = single.boxes[-1, :, 1] - single.boxes[-1, :, 0]
    assert (w_sym <= w_single).all() and (w_sym < w_single).any()


def test_periodic_angles_are_arcs_and_sound():
    """Acrobot spun fast: its angles cover whole turns within three steps. The boxes stay
    finite arcs (start in [-pi, pi), at most one turn long), the velocities inside
    Gymnasium's clips, and no sampled trajectory (in Gymnasium's wrapped coordinates)
    escapes."""
    name = "acrobot"
    model, scene = tiny_policy(name, seed=2), make_scene(name, SIZE)
    box = [[3.0, 3.1], [-0.2, 0.2], [9.0, 10.0], [-20.0, -18.0]]
    for mode in ("symbolic", "tight"):
        r = reach(model, scene, 3, box, config=_cfg(mode=mode, max_cells=8, split_depth=2))
        assert r.escapes == 0, mode
        for t in range(1, 4):
            for k in (0, 1):
                lo, hi = r.boxes[t, k]
                assert -math.pi - 1e-9 <= lo < math.pi and hi - lo <= 2 * math.pi + 1e-9
            assert abs(r.boxes[t, 2]).max() <= 4 * math.pi + 1e-9
            assert abs(r.boxes[t, 3]).max() <= 9 * math.pi + 1e-9
        assert np.abs(r.samples[..., :2]).max() <= math.pi


def test_nuisance_and_alpha_crown_sound():
    name = "cartpole"
    model = tiny_policy(name, seed=3)
    scene = make_scene(name, SIZE)
    nuis = {"camera_dx": (-0.5, 0.5), "camera_rot": (-0.02, 0.02), "brightness": (-0.03, 0.03)}
    for alpha in ("final", "full"):
        r = reach(
            model,
            scene,
            2,
            BOXES[name],
            nuisance=nuis,
            config=_cfg(alpha=alpha, alpha_steps=5, n_samples=1000, max_cells=8),
        )
        assert r.escapes == 0
        assert r.nuisance == {k: list(v) for k, v in nuis.items()}


def test_partitions_exact_count_and_refine_by_properties(case):
    name, model, scene = case
    for partition, k in (("uniform", 4), ("uniform", 3), ("refine", 3)):
        r = reach(
            model,
            scene,
            1,  # the counts are the initial cells'; refine scores them after one step
            BOXES[name],
            # (the 2000-sample soundness runs are test_every_mode_sound...'s)
            config=_cfg(
                partitions=k, partition=partition, max_cells=8, split_depth=2, n_samples=300
            ),
        )
        assert r.escapes == 0
        assert r.partitions == k == r.cells_initial.shape[0]
        # the initial cells cover the box exactly
        lo, hi = np.asarray(BOXES[name]).T
        assert (r.cells_initial[..., 0] >= lo).all() and (r.cells_initial[..., 1] <= hi).all()
    # refinement stops as soon as every property is verified
    r = reach(
        model,
        scene,
        2,
        BOXES[name],
        config=_cfg(partitions=8, partition="refine", max_cells=8, split_depth=0),
        properties={scene.state_names[0]: (-100.0, 100.0)},
    )
    assert r.partitions == 1 and r.stopped == "every property verified"


def test_time_budget_stops_at_a_step_boundary():
    name = "cartpole"
    model, scene = tiny_policy(name), make_scene(name, SIZE)
    r = reach(
        model,
        scene,
        50,
        BOXES[name],
        config=_cfg(budget_s=0.01, n_samples=100),
        properties={"x": (-100.0, 100.0)},
    )
    assert 0 <= r.horizon_done < 50 and r.boxes.shape[0] == r.horizon_done + 1
    assert r.samples.shape[0] == r.horizon_done + 1 and "time budget" in r.stopped
    # inside the property for the steps done, which verifies nothing about the rest
    p = r.properties[0]
    assert p["status"] == "unknown" and p["verified_until"] == r.horizon_done


def test_result_is_json_serialisable(case):
    name, model, scene = case
    r = reach(model, scene, 2, BOXES[name], config=_cfg(n_samples=300, max_cells=4))
    rec = json.loads(json.dumps(r.to_json()))
    assert len(rec["slackness_upper"]) == 3 and len(rec["width_ratio"]) == 3
    assert rec["boxes"] == r.boxes.tolist()
    assert len(rec["cell_boxes"]) == 3 and rec["cells_per_step"] == r.cells_per_step
    assert rec["horizon_done"] == 2


def test_properties_verified_violated_unknown():
    name = "pendulum"
    model = tiny_policy(name)
    scene = make_scene(name, SIZE)
    r = reach(
        model,
        scene,
        2,
        BOXES[name],
        config=_cfg(n_samples=300),
        properties={"theta": (0.3, 1.2), "theta_dot": (-0.3, 0.3)},
    )
    status = {p["variable"]: p for p in r.properties}
    # theta: the boxes stay inside [0.3, 1.2] for two steps (the box grows by under 0.1)
    assert status["theta"]["status"] == "verified" and "lost_at" not in status["theta"]
    # theta_dot: gravity alone adds about 15 sin(0.6) 0.05 = 0.4 rad/s in one step
    assert status["theta_dot"]["status"] == "violated"
    assert abs(status["theta_dot"]["counterexample"]["value"]) > 0.3
    assert status["theta_dot"]["lost_at"] >= 1
    # a property the boxes break but no sample does is "unknown", with the step it was lost
    hi = float(r.samples[:, :, 0].max())
    r = reach(
        model,
        scene,
        2,
        BOXES[name],
        config=_cfg(n_samples=300),
        properties={"theta": (0.0, hi + 1e-12)},
    )
    assert r.properties[0]["status"] == "unknown" and r.properties[0]["lost_at"] >= 1
    # a property the initial box itself breaks is never "verified"
    r = reach(
        model,
        scene,
        1,
        BOXES[name],
        config=_cfg(n_samples=50),
        properties={"theta": (d2r(40), 10.0)},
    )
    p = r.properties[0]
    assert p["status"] == "violated" and p["counterexample"]["step"] == 0 and p["lost_at"] == 0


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
        config=_cfg(n_samples=500, max_cells=8),
    )
    assert r.escapes == 0


def test_bad_input_is_named_before_any_bound():
    model = tiny_policy("pendulum")
    scene = make_scene("pendulum", SIZE)
    with pytest.raises(ValueError, match="horizon must be an integer >= 1, got 0"):
        reach(model, scene, 0, BOXES["pendulum"])
    with pytest.raises(ValueError, match=r"inverted interval for dimension 0 \('theta'\)"):
        reach(model, scene, 2, [[0.5, 0.4], [0.0, 0.0]])
    with pytest.raises(ValueError, match="initial box must be"):
        reach(model, scene, 2, [[0.5, 0.6]])
    with pytest.raises(ValueError, match="mode must be one of .*, got 'loose'"):
        reach(model, scene, 2, BOXES["pendulum"], config=ReachConfig(mode="loose"))
    with pytest.raises(
        ValueError, match="takes observations of 301 features but pendulum at 12 px"
    ):
        reach(model, make_scene("pendulum", 12), 2, BOXES["pendulum"])
    with pytest.raises(ValueError, match="has box actions but cartpole has discrete"):
        reach(model, make_scene("cartpole", SIZE), 2, BOXES["cartpole"])
    with pytest.raises(ValueError, match="property on unknown state variable 'omega'"):
        reach(model, scene, 1, BOXES["pendulum"], properties={"omega": (0, 1)})
    with pytest.raises(ValueError, match=r"property 'theta' must be \(lo, hi\) with lo <= hi"):
        reach(model, scene, 1, BOXES["pendulum"], properties={"theta": (1.0, 0.0)})
    with pytest.raises(ValueError, match="partitions=9 exceeds the cell budget max_cells=8"):
        ReachConfig(partitions=9, max_cells=8)
    with pytest.raises(ValueError, match="cut_order must be one of .*, got 'random'"):
        ReachConfig(cut_order="random")


def _twelve_cells(name, seed):
    """A tiny sharpened policy at SIZE px, its `Stepper`, and 12 box cells over BOXES[name]
    (no nuisance)."""
    from certgym.bounds import DTYPE
    from certgym.dynamics import get_system
    from certgym.reach.cells import Cells, partition_box
    from certgym.reach.step import Deployed, Stepper

    model, env = tiny_policy(name, seed=seed), make_env(name, image_size=SIZE)
    stepper = Stepper(Deployed(model, None), env.scene, get_system(name), env, _cfg())
    box = np.array(BOXES[name])
    clo, chi = partition_box(box[:, 0], box[:, 1], 12)
    lo, hi = torch.as_tensor(clo, dtype=DTYPE), torch.as_tensor(chi, dtype=DTYPE)
    none = torch.zeros(12, 0, dtype=DTYPE)
    return model, env, stepper, Cells.boxes(lo, hi, none, none, torch.arange(12))


@pytest.mark.parametrize("name", ["cartpole", "acrobot"])
def test_cells_batched_by_likeness_keep_their_own_decisions_and_halves_start_from_them(name):
    """`Stepper.decide` batches alike cells together (sorted by width, or by the neurons
    their parents' bounds leave unstable) and gives each decision back in its cell's place:
    12 nested boxes about one centre, largest first, in batches of 3 decide as in one batch
    (their widths are proportional, so every batch grids them alike: the same bounds up to
    the flat features' 1e-4). Halves then start from their parents' activation bounds
    (`Decision.pre`, inside them), and their outputs still hold the deployed actor."""
    from certgym.bounds import DTYPE
    from certgym.reach.cells import Cells, bisect

    model, env, stepper, _ = _twelve_cells(name, 1)
    box = torch.as_tensor(BOXES[name], dtype=DTYPE)
    c, r = box.mean(1), 0.5 * (box[:, 1] - box[:, 0])
    s = torch.linspace(1.0, 0.05, 12, dtype=DTYPE)[:, None]
    lo, hi = c - s * r, c + s * r
    none = torch.zeros(12, 0, dtype=DTYPE)
    cells = Cells.boxes(lo, hi, none, none, torch.arange(12))
    one = stepper.decide(cells)
    stepper.cfg.batch_cells = 3
    try:
        parts = stepper.decide(cells)
    finally:
        stepper.cfg.batch_cells = 64
    width = (one.out[5] - one.out[4]).abs()
    for a, b in zip(one.out[4:], parts.out[4:], strict=True):
        assert ((a - b).abs() <= 1e-6 * (1.0 + a.abs()) + 1e-3 * width).all()
    halves = bisect(cells, one.dim)
    kids = stepper.decide(halves, one.twice())
    assert (kids.pre[0] >= one.twice().pre[0]).all() and (kids.pre[1] <= one.twice().pre[1]).all()
    _assert_logits_hold(stepper, env, halves, kids)


def _assert_logits_hold(stepper, env, cells, dec, n=200):
    """The deployed float32 actor's logits at n sampled states of every cell (its corners
    first) lie inside the decision's logit bounds."""
    from certgym.bounds import DTYPE, Box

    z = Box(cells.lo, cells.hi).sample(n, generator=torch.Generator().manual_seed(0), corners=True)
    for k in range(cells.batch):
        obs = env.observe(z[k].numpy())
        with torch.no_grad():
            y = stepper.pol.module(torch.as_tensor(obs, dtype=torch.float32)).to(DTYPE)
        m = y.shape[1]
        assert ((dec.out[4][k, :m] <= y) & (y <= dec.out[5][k, :m])).all(), f"cell {k}"


def test_halves_of_a_relu_actor_skip_the_neurons_their_parents_show_stable(monkeypatch):
    """With the paper's ReLU actor (sharpened), halves start from their parents' activation
    bounds: fewer neurons get a CROWN pass than without them, every bound lies inside the
    parent's, and the logit bounds hold the deployed float32 actor at sampled states of every
    half (the corners included), in batches of 4."""
    import importlib

    from certgym.bounds import DTYPE
    from certgym.dynamics import get_system
    from certgym.reach.cells import Cells, bisect, partition_box
    from certgym.reach.step import Deployed, Stepper, hull_widths

    env = make_env("cartpole", image_size=SIZE)
    model = tiny_policy("cartpole", seed=3, sharpen=2.0, preset="paper6")
    stepper = Stepper(Deployed(model, None), env.scene, get_system("cartpole"), env, _cfg())
    stepper.cfg.batch_cells = 4
    box = np.array(BOXES["cartpole"])
    clo, chi = partition_box(box[:, 0], box[:, 1], 12)
    none = torch.zeros(12, 0, dtype=DTYPE)
    cells = Cells.boxes(
        torch.as_tensor(clo, dtype=DTYPE),
        torch.as_tensor(chi, dtype=DTYPE),
        none,
        none,
        torch.arange(12),
    )
    parent = stepper.decide(cells)
    halves, inherit = bisect(cells, parent.dim), parent.twice()
    ref = hull_widths(halves.variables_box())
    needed = []
    crown_mod = importlib.import_module("certgym.policy.crown")  # (not the function)
    real = crown_mod._crown_layer

    def counting(p, k, chunk, shallow=False, need=None):
        needed.append(int(need.sum()))
        return real(p, k, chunk, shallow, need)

    monkeypatch.setattr(crown_mod, "_crown_layer", counting)
    kids = stepper._fresh(halves, False, stepper.cfg.cells, ref, inherit.pre)  # CROWN on all
    with_prior = sum(needed)
    needed.clear()
    stepper._fresh(halves, False, stepper.cfg.cells, ref)
    assert 0 < with_prior < sum(needed)
    assert (kids.pre[0] >= inherit.pre[0]).all() and (kids.pre[1] <= inherit.pre[1]).all()
    _assert_logits_hold(stepper, env, halves, kids)


@pytest.mark.parametrize("name", ["cartpole", "acrobot"])
def test_the_dynamics_give_each_cell_the_same_successor_in_any_batch(name, monkeypatch):
    """The dynamics run on all of a step's cells in one batch in this process
    (`DYNAMICS_BATCH`): each successor is computed row by row, so batches of 5 give the same
    floats."""
    import certgym.reach.step as step_mod

    _, _, stepper, cells = _twelve_cells(name, 1)
    dec = stepper.decide(cells)
    whole = stepper.successors(cells, dec)
    monkeypatch.setattr(step_mod, "DYNAMICS_BATCH", 5)
    parts = stepper.successors(cells, dec)
    assert whole.batch == parts.batch > 12  # (some cells go on with both actions)
    for f in ("lA", "lb", "uA", "ub", "lo", "hi"):
        assert torch.equal(getattr(whole, f), getattr(parts, f)), f


@pytest.mark.parametrize("name, seed", [("cartpole", 1), ("acrobot", 2)])
def test_finer_grid_try_is_sound_and_never_looser(name, seed):
    """`fine_cells`: a cell's decision on a finer pixel grid, inheriting its coarse one, keeps
    the action the deployed actor (`predict`) takes at every sampled state of the cell (the
    corners included), never allows an action the coarse grid ruled out, keeps its logit
    bounds inside the coarse ones, and decides more cells. `near` is 0 exactly on the decided
    cells."""
    from certgym.bounds import DTYPE, Box

    model, env, stepper, cells = _twelve_cells(name, seed)
    pol, lo, hi = stepper.pol, cells.lo, cells.hi
    coarse = stepper.decide(cells)
    fine = stepper.decide(cells, coarse, grid=4 * stepper.cfg.cells)
    assert not (fine.possible & ~coarse.possible).any()
    assert (fine.out[4] >= coarse.out[4]).all() and (fine.out[5] <= coarse.out[5]).all()
    assert (fine.out[5] - fine.out[4]).sum() < (coarse.out[5] - coarse.out[4]).sum()
    assert fine.undecided.sum() < coarse.undecided.sum()
    for dec in (coarse, fine):
        assert ((dec.near == 0) == ~dec.undecided).all() and (dec.near >= 0).all()
    z = Box(lo, hi).sample(300, generator=torch.Generator().manual_seed(0))
    for c in range(12):
        obs = env.observe(z[c].numpy())
        taken = np.unique(model.predict(obs, deterministic=True)[0])
        assert fine.possible[c, taken].all(), f"cell {c}: action {taken} ruled out"
        # the real-valued network on the same observations, within the logit bounds
        y = stepper.bounder.net(torch.as_tensor(obs, dtype=DTYPE))
        n = y.shape[1]
        lo, hi = fine.out[4][c, :n], fine.out[5][c, :n]
        x = torch.as_tensor(obs, dtype=DTYPE)

        def exact(idx, x=x, lo=lo, hi=hi):  # the real network where float64 says out
            i, k = idx
            return exact_forward(pol.module, x[i])[k], float(lo[k]), float(hi[k])

        assert_sound(y, lo[None], hi[None], exact, f"cell {c}: logits")
        # and the deployed float32 forward pass (the bounds are the float32 network's)
        with torch.no_grad():
            y32 = pol.module(torch.as_tensor(obs, dtype=torch.float32)).to(DTYPE)
        assert ((lo <= y32) & (y32 <= hi)).all(), f"cell {c}: float32 logits"


@pytest.mark.parametrize("name, seed", [("cartpole", 1), ("acrobot", 2)])
def test_successors_start_where_their_action_is_possible(name, seed):
    """`Stepper.where_possible`: every sampled state of a cell (the corners included) that the
    deployed actor (`predict`) sends to action a lies in the cell cut down for a, which lies
    in the cell; on some cells the cut removes something."""
    from certgym.bounds import Box

    model, env, stepper, cells = _twelve_cells(name, seed)
    lo, hi = cells.lo, cells.hi
    dec = stepper.decide(cells)
    cell, action = dec.possible.nonzero(as_tuple=True)
    cut = stepper.where_possible(cells[cell], dec[cell], action)
    assert (cut.lo >= lo[cell]).all() and (cut.hi <= hi[cell]).all()
    assert ((cut.hi - cut.lo) < (hi[cell] - lo[cell])).any()
    z = Box(lo, hi).sample(300, generator=torch.Generator().manual_seed(0), corners=True)
    for p in range(len(cell)):
        c, a = int(cell[p]), int(action[p])
        taken = model.predict(env.observe(z[c].numpy()), deterministic=True)[0]
        pts = z[c][torch.as_tensor(taken == a)]
        assert ((pts >= cut.lo[p]) & (pts <= cut.hi[p])).all(), f"cell {c}, action {a}"


def test_successors_of_symbolic_cells_start_where_their_action_is_possible():
    """The same one step later, on symbolic cells (linear in their initial states) with a
    nuisance box: every sampled trajectory inside a cell at step 1 (its initial state in the
    root, its state between the functions and in the box, its nuisance draw in the box) that
    the deployed actor sends to action a has its initial state in the cut root (tolerance 0)
    and its state in the cut box (Gymnasium's float64 state: within `CHECK_TOL`)."""
    from certgym.bounds import DTYPE
    from certgym.dynamics import get_system
    from certgym.reach import check
    from certgym.reach.cells import Cells, partition_box
    from certgym.reach.loop import _decide
    from certgym.reach.step import Deployed, Stepper

    name = "cartpole"
    model = tiny_policy(name, seed=4)  # (a seed on which some symbolic cells are cut)
    env = make_env(name, image_size=SIZE, nuisance={"camera_dx": (-0.5, 0.5)})
    system, pol = get_system(name), Deployed(model, None)
    stepper = Stepper(pol, env.scene, system, env, _cfg(mode="symbolic", split_depth=3))
    box = np.array(BOXES[name])
    clo, chi = partition_box(box[:, 0], box[:, 1], 6)
    W = stepper.w_lo.shape[0]
    cells = Cells.boxes(
        torch.as_tensor(clo, dtype=DTYPE),
        torch.as_tensor(chi, dtype=DTYPE),
        stepper.w_lo.expand(6, W),
        stepper.w_hi.expand(6, W),
        torch.arange(6),
    )
    parts, dec, _, _ = _decide(stepper, cells, 3, 10**6)
    cells = stepper.successors(parts, dec)  # step 1: linear in the initial states
    rng = np.random.default_rng(0)
    z0 = check.initial_samples(box[:, 0], box[:, 1], 1500, rng)
    xs = check.simulate(pol, system, env, z0, 1, np.random.default_rng(1))
    w = np.random.default_rng(2).uniform(-0.5, 0.5, (len(z0), 1))
    taken = model.predict(env.observe(xs[1], w), deterministic=True)[0]
    parts, dec, _, _ = _decide(stepper, cells, 3, 10**6)
    cell, action = dec.possible.nonzero(as_tuple=True)
    cut = stepper.where_possible(parts[cell], dec[cell], action)
    assert ((cut.root_hi - cut.root_lo) < (parts.root_hi[cell] - parts.root_lo[cell])).any()
    z, x, wt = (torch.as_tensor(v, dtype=DTYPE) for v in (z0, xs[1], w))
    tol = check.CHECK_TOL
    in_root = ((z[:, None] >= parts.root_lo) & (z[:, None] <= parts.root_hi)).all(2)
    fl = torch.einsum("pij,nj->npi", parts.lA, z) + parts.lb
    fu = torch.einsum("pij,nj->npi", parts.uA, z) + parts.ub
    in_x = (
        (x[:, None] >= torch.maximum(fl, parts.lo) - tol)
        & (x[:, None] <= torch.minimum(fu, parts.hi) + tol)
    ).all(2)
    in_w = ((wt[:, None] >= parts.w_lo) & (wt[:, None] <= parts.w_hi)).all(2)
    member = in_root & in_x & in_w
    checked = 0
    for q in range(len(cell)):
        p, a = int(cell[q]), int(action[q])
        sel = member[:, p] & torch.as_tensor(taken == a)
        assert ((z[sel] >= cut.root_lo[q]) & (z[sel] <= cut.root_hi[q])).all(), (p, a)
        assert ((x[sel] >= cut.lo[q] - tol) & (x[sel] <= cut.hi[q] + tol)).all(), (p, a)
        checked += int(sel.sum())
    assert checked > 0


def test_cut_variable_shares_the_unexplained_slack_by_relative_width():
    """The variable a cell is cut along: its bound's coefficient times its width, plus a share
    of the width the coefficients leave unexplained, in proportion to each variable's width
    relative to the step's set. A bound with all-zero coefficients (CROWN's, on a cell with a
    wide angle) is cut along the relatively widest variable, not variable 0 (which kept such
    cells as x slivers with the whole theta range); where a coefficient explains the bound,
    its variable is cut."""
    from certgym.bounds import DTYPE, Box
    from certgym.dynamics import get_system
    from certgym.reach.step import Deployed, Stepper

    env = make_env("cartpole", image_size=SIZE)
    stepper = Stepper(
        Deployed(tiny_policy("cartpole"), None), env.scene, get_system("cartpole"), env, _cfg()
    )
    Z = Box(
        torch.tensor([[0.0, 0.0, -0.05, 0.0]] * 2, dtype=DTYPE),
        torch.tensor([[0.001, 0.0, 0.05, 0.0]] * 2, dtype=DTYPE),
    )
    ref = torch.tensor([0.2, 0.0, 0.1, 0.0], dtype=DTYPE)
    c, d = stepper.bounder.C.shape[0], 4
    lA, uA = torch.zeros(2, c, d, dtype=DTYPE), torch.zeros(2, c, d, dtype=DTYPE)
    lA[1, 2:, 0] = 1e4  # cell 1: x's coefficient times its width explains half the bound
    lo = torch.full((2, c), -10.0, dtype=DTYPE)
    hi = torch.full((2, c), 10.0, dtype=DTYPE)
    raw = (
        lA,
        torch.full((2, c), -10.0, dtype=DTYPE),
        uA,
        torch.full((2, c), 10.0, dtype=DTYPE),
        lo,
        hi,
    )
    dec = stepper.bounder.judge(raw, Z, ref)
    assert dec.undecided.all()
    assert dec.dim.tolist() == [2, 0]
    assert (dec.score > 0).all()  # so the budget cuts them too


def test_cuts_go_first_to_cells_whose_successors_leave_the_sampled_hull():
    """cut_order="samples": a cell whose successors (one per possible action) stay inside the
    sampled states' hull scores 0; one whose successors reach out of it scores how far, in
    units of the hull's widths (here about 0.49 along x beyond a hull under 0.02 wide in x);
    and runs with either cut order stay sound and never looser than one box."""
    from certgym.bounds import DTYPE
    from certgym.dynamics import get_system
    from certgym.reach.cells import Cells
    from certgym.reach.loop import _outside
    from certgym.reach.step import Deployed, Stepper

    env = make_env("cartpole", image_size=SIZE)
    stepper = Stepper(
        Deployed(tiny_policy("cartpole"), None), env.scene, get_system("cartpole"), env, _cfg()
    )
    lo = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.5, 0.0, 0.0, 0.0]], dtype=DTYPE)
    hi = torch.tensor([[0.01, 0.0, 0.01, 0.0], [0.51, 0.0, 0.01, 0.0]], dtype=DTYPE)
    cells = Cells.boxes(
        lo,
        hi,
        stepper.w_lo[None].expand(2, -1),
        stepper.w_hi[None].expand(2, -1),
        torch.zeros(2, dtype=torch.long),
    )
    dec = stepper.decide(cells)
    dec.possible[:] = True  # both actions, as on an undecided cell
    first = stepper.successors(cells[:1], dec[:1])
    hull = np.stack([first.lo.amin(0).numpy(), first.hi.amax(0).numpy()], -1)
    out = _outside(stepper, cells, dec, torch.arange(2), hull)
    assert out[0] == 0.0
    width_x = hull[0, 1] - hull[0, 0]
    assert width_x < 0.02 and out[1] >= (0.5 - 0.02) / width_x
    name, model, scene = "cartpole", tiny_policy("cartpole", seed=1), make_scene("cartpole", SIZE)
    single = reach(model, scene, 3, BOXES[name], config=_cfg(n_samples=300, **SINGLE))
    for order in ("samples", "score"):
        r = reach(
            model, scene, 3, BOXES[name], config=_cfg(max_cells=4, split_depth=6, cut_order=order)
        )
        assert r.escapes == 0 and _inside(r.boxes, single.boxes)


def test_limits_on_a_wrapped_angle_meet_its_arcs():
    """A system may limit a wrapped angle to (-pi, pi), Gymnasium's range; the successors
    were clipped to it as plain intervals, cutting an arc that passes pi (508 of 2000
    trajectories escaped)."""
    import dataclasses

    from certgym.dynamics import get_system

    name = "acrobot"
    base = get_system(name)
    limited = dataclasses.replace(
        base, limits={**base.limits, "theta1": (-math.pi, math.pi), "theta2": (-math.pi, math.pi)}
    )
    box = [[2.9, 3.0], [0.0, 0.1], [0.0, 1.0], [0.0, 0.5]]
    r = reach(
        tiny_policy(name),
        make_scene(name, SIZE),
        1,
        box,
        system=limited,
        env=make_env(name, image_size=SIZE),
        config=_cfg(max_cells=4, split_depth=1),
    )
    assert r.escapes == 0 and r.boxes[1, 0, 1] > math.pi  # the arc runs past pi
