"""The rounding helpers: `split_edges` (exact, monotone cell end points) and the one-ulp
steps `down` / `up`, checked against exact rationals."""

from __future__ import annotations

import math
from fractions import Fraction

import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from certgym.bounds import DTYPE, split_edges
from certgym.bounds.rounding import down, up, widen

finite = st.floats(-1e300, 1e300, allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(
    a=finite,
    w=st.one_of(st.just(0.0), st.floats(0.0, 1e-12), st.floats(0.0, 1e4), finite.map(abs)),
    n=st.integers(1, 64),
)
@example(a=0.0, w=2.2250738585e-313, n=12)  # a subnormal width (CI drew it once)
def test_split_edges_is_exact_at_the_ends_and_monotone(a, w, n):
    lo = torch.tensor([a, -a, a * 1e-300], dtype=DTYPE)
    hi = torch.minimum(lo + w, torch.tensor(1.7e308, dtype=DTYPE))
    e = split_edges(lo, hi, n)
    assert e.shape == (3, n + 1)
    assert torch.equal(e[:, 0], lo) and torch.equal(e[:, -1], hi)
    assert bool((e[:, 1:] >= e[:, :-1]).all())
    assert bool((e >= lo[:, None]).all()) and bool((e <= hi[:, None]).all())
    # cells [e_k, e_k+1] share end points by construction: every real of [lo, hi] is in one
    if n > 1 and w > 0 and abs(a) < 1e6:
        # and they are close to the uniform cut (to a relative 1e-12, and a few of the
        # smallest subnormals' spacing, 2^-1074, which is what relative closeness comes to
        # for subnormal widths: there both cuts are multiples of it)
        ref = lo[:, None] + (hi - lo)[:, None] * torch.linspace(0, 1, n + 1, dtype=DTYPE)
        tiny = 64 * 2.0**-1074
        assert torch.allclose(e, ref, rtol=1e-12, atol=1e-12 * (abs(a) + w) + tiny)


@settings(max_examples=200, deadline=None)
@given(x=finite, y=finite)
def test_down_and_up_bracket_one_operation(x, y):
    tx, ty = torch.tensor([x], dtype=DTYPE), torch.tensor([y], dtype=DTYPE)
    for exact, got in (
        (Fraction(x) + Fraction(y), tx + ty),
        (Fraction(x) - Fraction(y), tx - ty),
        (Fraction(x) * Fraction(y), tx * ty),
    ):
        lo, hi = down(got), up(got)
        if torch.isfinite(got).all():
            assert Fraction(float(lo)) <= exact <= Fraction(float(hi))
    lo, hi = widen(tx, tx, 1e-300)
    assert Fraction(float(lo)) <= Fraction(x) - Fraction(1e-300)
    assert Fraction(float(hi)) >= Fraction(x) + Fraction(1e-300)


def test_nearest_is_per_thread():
    """Inside `nearest()` one thread's `down`/`up` return their argument; bounds computed on
    another thread meanwhile must still round outward."""
    import threading

    from certgym.bounds.rounding import nearest

    x = torch.tensor([1.0], dtype=torch.float64)
    inside, outside, done = threading.Event(), threading.Event(), []

    def other():
        inside.wait()
        done.append((float(down(x)), float(up(x))))
        outside.set()

    t = threading.Thread(target=other)
    t.start()
    with nearest():
        assert float(down(x)) == 1.0 == float(up(x))
        inside.set()
        outside.wait(10)
    t.join()
    assert done == [(math.nextafter(1.0, 0.0), math.nextafter(1.0, 2.0))]
