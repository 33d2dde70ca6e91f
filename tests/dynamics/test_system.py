"""`System`: built by keyword, validated, and its state accessors."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from certgym.bounds import ops
from certgym.dynamics import SYSTEMS, System


def _step(x, u):
    return ops.stack([x[:, 0] + 0.1 * x[:, 1], x[:, 1] + 0.1 * u], -1)


GOOD = dict(
    name="mass", state_names=("pos", "vel"), step=_step, action="discrete", inputs=(-1.0, 1.0)
)


def test_keyword_built_with_defaults():
    s = System(**GOOD)
    assert s.n_x == 2 and s.index("vel") == 1 and s.wrapped == () and s.limits == {}
    assert s.action_input(0) == -1.0 and s.step_batch is None and s.gym_id is None
    with pytest.raises(TypeError):
        System("mass", ("pos", "vel"), _step, "discrete")  # positional arguments are refused


@pytest.mark.parametrize(
    "change, exc, match",
    [
        (dict(name=""), TypeError, "name must be a non-empty string"),
        (dict(state_names="pos"), TypeError, "state_names must be a sequence of strings"),
        (
            dict(state_names=("pos", "pos")),
            ValueError,
            r"distinct and non-empty, got \('pos', 'pos'\)",
        ),
        (dict(step=3), TypeError, "step must be callable, got 3"),
        (dict(action="continuous"), ValueError, r"action must be one of \('discrete', 'box'\)"),
        (dict(inputs=(1.0,)), ValueError, "at least two"),
        (dict(inputs=("a", "b")), TypeError, "inputs must be numbers"),
        (dict(inputs=(0.0, float("nan"))), ValueError, "inputs must be finite"),
        (dict(action="box"), ValueError, "inputs are for discrete actions"),
        (dict(wrapped=("angle",)), ValueError, r"wrapped angles \['angle'\] are not state"),
        (dict(limits={"acc": (0, 1)}), ValueError, "limits for 'acc'"),
        (
            dict(limits={"vel": (1, 0)}),
            ValueError,
            r"limits\['vel'\] must be \(lo, hi\) with lo <= hi",
        ),
        (dict(limits={"vel": 3}), ValueError, r"limits\['vel'\] must be \(lo, hi\)"),
        (dict(get_state="state"), TypeError, "get_state must be callable"),
        (dict(step_batch=5), TypeError, "step_batch must be callable or None"),
    ],
)
def test_bad_fields_are_named(change, exc, match):
    with pytest.raises(exc, match=match):
        System(**{**GOOD, **change})
    with pytest.raises(ValueError, match="unknown state variable 'acc'"):
        System(**GOOD).index("acc")


def test_state_accessors_read_and_set_the_inner_env():
    s = SYSTEMS["cartpole"]
    env = gym.make("CartPole-v1")
    env.reset(seed=0)
    s.set_state(env, [0.1, 0.2, 0.3, 0.4])
    assert np.allclose(s.get_state(env), [0.1, 0.2, 0.3, 0.4])
    assert env.unwrapped.steps_beyond_terminated is None
    assert SYSTEMS["acrobot"].wrapped_index == (0, 1)
    lo, hi = SYSTEMS["acrobot"].limit_arrays()
    assert np.isinf(lo[0]) and hi[3] == pytest.approx(9 * np.pi)
