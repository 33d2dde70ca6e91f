"""The ops namespace: math written once, run on tensors, Intervals and LinearBounds.

Holds the elementwise functions (`sin`, `cos`, `tanh`, `sigmoid`, `relu`, `leaky_relu`,
`clamp`, `abs`, `square`, `reciprocal`, `f32`), the two-argument ones (`minimum`, `maximum`,
`clip`: the second and third arguments may be bounded too), the piecewise op `where` with its
conditions (`less`, `less_equal`, `greater`, `greater_equal`, combined with `&`, `|`, `~`;
`Condition`) and the structural helpers (`stack`, `cat`). Pose maps, transforms and the
dynamics of every system are written against this module, so the function that renders an
image or steps a simulation is the same function that is bounded:

    >>> import torch
    >>> from certgym.bounds import Box, LinearBounds, ops
    >>> def f(theta, thdot, u):
    ...     return ops.sin(theta) * thdot + u / 2.0
    >>> f(torch.tensor(0.3), torch.tensor(1.0), torch.tensor(0.5)).item() == (
    ...     torch.sin(torch.tensor(0.3)) + 0.25).item()
    True
    >>> z = LinearBounds.variables(Box([0.2, 0.9, 0.4], [0.4, 1.1, 0.6]))
    >>> y = f(z[:, 0], z[:, 1], z[:, 2])
    >>> bool(y.lower() <= f(*[torch.tensor(0.3), torch.tensor(1.0), torch.tensor(0.5)]))
    True

Arithmetic (+ - * / @ and `** 2`) works through the operators of each type.

Piecewise code reads as it does in NumPy. MountainCar's wall, `if position <= min_position and
velocity < 0: velocity = 0`, is

    >>> def wall(position, velocity, min_position=-1.2):
    ...     hit = less_equal(position, min_position) & less(velocity, 0.0)
    ...     return where(hit, 0.0, velocity)
    >>> wall(torch.tensor([-1.2, -1.2, 0.0]), torch.tensor([-0.5, 0.5, -0.5])).tolist()
    [0.0, 0.5, -0.5]
    >>> z = LinearBounds.variables(Box([-1.3, -0.1], [-1.1, 0.2]))
    >>> v = wall(z[:, 0], z[:, 1])  # undecided: the hull of 0 and the velocity's bounds
    >>> float(v.lower()) <= -0.1 and float(v.upper()) >= 0.2
    True

On tensors every op is the exact torch (= NumPy) function; on Intervals and LinearBounds it is
a sound bound: a condition is decided where the bounds of `x - y` are on one side of 0 over the
whole box, and an undecided `where` takes the hull of both branches.
"""

from __future__ import annotations

import torch
from torch import Tensor

from certgym.bounds.interval import Interval
from certgym.bounds.linear import DTYPE, LinearBounds
from certgym.bounds.relax import get_relaxation
from certgym.bounds.rounding import down, up

Bounded = (Interval, LinearBounds)


def _apply(name: str, v, **params):
    op = get_relaxation(name, **params)
    if isinstance(v, Bounded):
        return v.apply(op)
    if not isinstance(v, Tensor):
        v = torch.as_tensor(v, dtype=DTYPE)
    return op.f(v)


def sin(v):
    return _apply("sin", v)


def cos(v):
    return _apply("cos", v)


def tanh(v):
    return _apply("tanh", v)


def sigmoid(v):
    return _apply("sigmoid", v)


def relu(v):
    return _apply("relu", v)


def leaky_relu(v, negative_slope: float = 0.01):
    return _apply("leaky_relu", v, negative_slope=negative_slope)


def clamp(v, min: float | None = None, max: float | None = None):  # noqa: A002
    """`min(max(v, min), max)` with constant limits (either may be None)."""
    return _apply("clamp", v, min=min, max=max)


def _is_number(c) -> bool:
    return isinstance(c, (int, float)) and not isinstance(c, bool)


def _check_operand(v, where: str):
    if isinstance(v, (Tensor, Interval, LinearBounds)) or _is_number(v):
        return v
    raise TypeError(
        f"ops.{where}: operands must be tensors, numbers, Intervals or LinearBounds; got "
        f"{type(v).__name__}"
    )


def minimum(v, c):
    """The elementwise minimum of v and c, as `np.minimum`. Either may be bounded; a constant
    c uses the clamp relaxation, a bounded one `v - relu(v - c)` (exact where decided),
    intersected with the interval `[min(lo), min(hi)]`."""
    return _min_max(v, c, "minimum")


def maximum(v, c):
    """The elementwise maximum of v and c, as `np.maximum` (see `minimum`): `v + relu(c - v)`."""
    return _min_max(v, c, "maximum")


def _min_max(v, c, which: str):
    _check_operand(v, which)
    _check_operand(c, which)
    if _is_number(c) and not _is_number(v):
        return _apply(which, v, c=c)
    if _is_number(v) and not _is_number(c):
        return _apply(which, c, c=v)
    if not isinstance(v, Bounded) and not isinstance(c, Bounded):
        v, c = _as_tensor(v), _as_tensor(c)
        return torch.minimum(v, c) if which == "minimum" else torch.maximum(v, c)
    if isinstance(v, LinearBounds) or isinstance(c, LinearBounds):
        box = (v if isinstance(v, LinearBounds) else c).box
        shape = _shape_of((v, c))
        v, c = _lift(v, box, shape), _lift(c, box, shape)
        r = v - relu(v - c) if which == "minimum" else v + relu(c - v)
        pick = torch.minimum if which == "minimum" else torch.maximum
        lo = torch.maximum(r.lo, pick(v.lo, c.lo).expand(r.shape))
        hi = torch.minimum(r.hi, pick(v.hi, c.hi).expand(r.shape))
        return LinearBounds(r.lA, r.lb, r.uA, r.ub, box, lo, hi)
    v, c = _as_interval(v), _as_interval(c)
    pick = torch.minimum if which == "minimum" else torch.maximum
    return Interval(*torch.broadcast_tensors(pick(v.lo, c.lo), pick(v.hi, c.hi)))


def clip(v, lo=None, hi=None):
    """`np.clip(v, lo, hi)` = `minimum(maximum(v, lo), hi)`; lo and hi may be bounded values,
    constants or None (no limit on that side)."""
    if lo is None and hi is None:
        raise ValueError("ops.clip: give at least one of lo and hi")
    if (lo is None or _is_number(lo)) and (hi is None or _is_number(hi)):
        if lo is not None and hi is not None and lo > hi:  # NumPy gives hi everywhere then
            return maximum(minimum(v, hi), hi) if not isinstance(v, Bounded) else _full(v, hi)
        return clamp(v, lo, hi)
    out = v if lo is None else maximum(v, lo)
    return out if hi is None else minimum(out, hi)


def _full(v, c):
    if isinstance(v, LinearBounds):
        return LinearBounds.constant(torch.full_like(v.lb, float(c)), v.box)
    return Interval.point(torch.full_like(v.lo, float(c)))


# ------------------------------------------------------------------------------------ where


class Condition:
    """A comparison of bounded values, decided per element over the whole box: `always` (bool
    tensor) where it holds at every point, `never` where it holds at none; elsewhere it is
    undecided. Combine with `&`, `|` and `~` (also with bool tensors), and use in `where`.

    Built by `less`, `less_equal`, `greater`, `greater_equal` when an operand is bounded; on
    plain tensors those give ordinary bool tensors instead.
    """

    __slots__ = ("always", "never", "box")

    def __init__(self, always: Tensor, never: Tensor, box=None):
        self.always, self.never, self.box = always, never, box

    @staticmethod
    def _of(c) -> Condition:
        if isinstance(c, Condition):
            return c
        if isinstance(c, bool) or (isinstance(c, Tensor) and c.dtype == torch.bool):
            c = torch.as_tensor(c)
            return Condition(c, ~c)
        raise TypeError(
            f"Condition: cannot combine with {type(c).__name__}; use bool tensors or conditions "
            "from ops.less, ops.less_equal, ops.greater, ops.greater_equal"
        )

    def __and__(self, other) -> Condition:
        o = Condition._of(other)
        return Condition(self.always & o.always, self.never | o.never, self.box or o.box)

    __rand__ = __and__

    def __or__(self, other) -> Condition:
        o = Condition._of(other)
        return Condition(self.always | o.always, self.never & o.never, self.box or o.box)

    __ror__ = __or__

    def __invert__(self) -> Condition:
        return Condition(self.never, self.always, self.box)

    def __bool__(self):
        raise TypeError(
            "Condition: a bounded comparison has no single truth value; use ops.where(cond, a, b)"
        )

    def __repr__(self) -> str:
        return f"Condition(shape={tuple(self.always.shape)})"


def _compare(x, y, strict: bool, where: str):
    _check_operand(x, where)
    _check_operand(y, where)
    if not isinstance(x, Bounded) and not isinstance(y, Bounded):
        x, y = _as_tensor(x), _as_tensor(y)
        return torch.lt(x, y) if strict else torch.le(x, y)
    # decided from sound bounds of x - y (its linear part keeps the correlation of x and y)
    d = x - y
    lo, hi = d.lo, d.hi
    box = d.box if isinstance(d, LinearBounds) else None
    if strict:
        return Condition(hi < 0, lo >= 0, box)
    return Condition(hi <= 0, lo > 0, box)


def less(x, y):
    """`x < y`: a bool tensor on tensors, a `Condition` when either is bounded."""
    return _compare(x, y, True, "less")


def less_equal(x, y):
    """`x <= y` (see `less`)."""
    return _compare(x, y, False, "less_equal")


def greater(x, y):
    """`x > y` (see `less`)."""
    return _compare(y, x, True, "greater")


def greater_equal(x, y):
    """`x >= y` (see `less`)."""
    return _compare(y, x, False, "greater_equal")


def where(cond, a, b):
    """`a` where `cond` holds, else `b`, elementwise (`torch.where` / `np.where`).

    `cond` is a bool tensor, or a `Condition` from `less` and friends. On bounded values each
    element is `a`'s bounds where the condition is decided true, `b`'s where decided false and
    the hull of both where undecided. The hull of two LinearBounds keeps a linear side: the
    lower side of `a`, shifted down by the largest amount (over the box) by which it exceeds
    `b`'s, or the same with the roles swapped, whichever is higher at the box centre.
    """
    if not isinstance(cond, Condition) and not (
        isinstance(cond, bool) or (isinstance(cond, Tensor) and cond.dtype == torch.bool)
    ):
        raise TypeError(
            "ops.where: cond must be a bool tensor or a Condition from ops.less, "
            f"ops.less_equal, ops.greater or ops.greater_equal; got {type(cond).__name__}"
        )
    _check_operand(a, "where")
    _check_operand(b, "where")
    bounded = isinstance(a, Bounded) or isinstance(b, Bounded) or isinstance(cond, Condition)
    if not bounded:
        return torch.where(torch.as_tensor(cond), _as_tensor(a), _as_tensor(b))
    c = Condition._of(cond)
    box = next((v.box for v in (a, b) if isinstance(v, LinearBounds)), c.box)
    if box is not None:
        shape = _shape_of((a, b), c)
        a, b = _lift(a, box, shape), _lift(b, box, shape)
        return _where_linear(c, a, b)
    a, b = _as_interval(a), _as_interval(b)
    shape = torch.broadcast_shapes(a.lo.shape, b.lo.shape, c.always.shape)
    al, ah, bl, bh = (t.expand(shape) for t in (a.lo, a.hi, b.lo, b.hi))
    yes, no = c.always.expand(shape), c.never.expand(shape)
    lo = torch.where(yes, al, torch.where(no, bl, torch.minimum(al, bl)))
    hi = torch.where(yes, ah, torch.where(no, bh, torch.maximum(ah, bh)))
    return Interval(lo, hi)


def _where_linear(c: Condition, a: LinearBounds, b: LinearBounds) -> LinearBounds:
    shape = torch.broadcast_shapes(a.shape, b.shape, c.always.shape)
    a, b = a._broadcast_to(shape), b._broadcast_to(shape)
    yes, no = c.always.expand(shape), c.never.expand(shape)
    box = a.box
    # the hull: each side of a or b shifted by the concretised gap between the two sides (the
    # gap is an exact linear function, bounded with the engine's outward rounding)
    gap_l = _side(a, True) - _side(b, True)  # la - lb
    gap_u = _side(b, False) - _side(a, False)  # ub - ua
    zero = torch.zeros_like(a.lb)
    sa_l, sb_l = up(torch.maximum(gap_l.hi, zero)), up(torch.maximum(-gap_l.lo, zero))
    sa_u, sb_u = up(torch.maximum(gap_u.hi, zero)), up(torch.maximum(-gap_u.lo, zero))
    la_b, lb_b = down(a.lb - sa_l), down(b.lb - sb_l)  # a's (b's) lower side, below both
    ua_b, ub_b = up(a.ub + sa_u), up(b.ub + sb_u)
    ca = (a.lA * box.centre.view((-1,) + (1,) * (a.ndim - 1) + (box.dim,))).sum(-1)
    cb = (b.lA * box.centre.view((-1,) + (1,) * (b.ndim - 1) + (box.dim,))).sum(-1)
    take_a_l = ca + la_b >= cb + lb_b
    cau = (a.uA * box.centre.view((-1,) + (1,) * (a.ndim - 1) + (box.dim,))).sum(-1)
    cbu = (b.uA * box.centre.view((-1,) + (1,) * (b.ndim - 1) + (box.dim,))).sum(-1)
    take_a_u = cau + ua_b <= cbu + ub_b
    h_lA = torch.where(take_a_l[..., None], a.lA, b.lA)
    h_lb = torch.where(take_a_l, la_b, lb_b)
    h_uA = torch.where(take_a_u[..., None], a.uA, b.uA)
    h_ub = torch.where(take_a_u, ua_b, ub_b)
    y4, n4 = yes[..., None], no[..., None]
    return LinearBounds(
        torch.where(y4, a.lA, torch.where(n4, b.lA, h_lA)),
        torch.where(yes, a.lb, torch.where(no, b.lb, h_lb)),
        torch.where(y4, a.uA, torch.where(n4, b.uA, h_uA)),
        torch.where(yes, a.ub, torch.where(no, b.ub, h_ub)),
        box,
        torch.where(yes, a.lo, torch.where(no, b.lo, torch.minimum(a.lo, b.lo))),
        torch.where(yes, a.hi, torch.where(no, b.hi, torch.maximum(a.hi, b.hi))),
    )


def _side(x: LinearBounds, lower: bool) -> LinearBounds:
    """One side of x as exact bounds of that affine function itself."""
    A, b = (x.lA, x.lb) if lower else (x.uA, x.ub)
    return LinearBounds(A, b, A, b, x.box)


def _as_tensor(v) -> Tensor:
    return v if isinstance(v, Tensor) else torch.as_tensor(v, dtype=DTYPE)


def _as_interval(v) -> Interval:
    if isinstance(v, Interval):
        return v
    return Interval.point(_as_tensor(v))


def _shape_of(items, cond=None):
    """The broadcast shape (B, ...) of the bounded operands (and a condition)."""
    shapes = [tuple(v.shape) for v in items if isinstance(v, Bounded)]
    if cond is not None:
        shapes.append(tuple(cond.always.shape))
    try:
        return torch.broadcast_shapes(*shapes)
    except RuntimeError:
        raise ValueError(f"ops: operands of shapes {shapes} do not broadcast") from None


def _lift(v, box, shape) -> LinearBounds:
    """v as LinearBounds of `shape` over `box` (constants and Intervals broadcast to it)."""
    if isinstance(v, LinearBounds):
        return v._broadcast_to(shape)
    if isinstance(v, Interval):
        lo, hi = v.lo.expand(shape), v.hi.expand(shape)
        return LinearBounds.from_interval(lo, hi, box)
    t = torch.as_tensor(v, dtype=DTYPE, device=box.device).expand(shape)
    return LinearBounds.constant(t, box)


def abs(v):  # noqa: A001
    return _apply("abs", v)


def square(v):
    return _apply("square", v)


def reciprocal(v):
    return _apply("reciprocal", v)


def f32(v):
    """Round to float32 and back: mirrors arithmetic that NumPy performs in float32."""
    return _apply("f32", v)


def stack(items, dim: int = -1):
    """torch.stack for tensors, Intervals or LinearBounds (constants are lifted)."""
    items = list(items)
    if any(isinstance(i, LinearBounds) for i in items):
        return LinearBounds.stack(items, dim)
    if any(isinstance(i, Interval) for i in items):
        items = [i if isinstance(i, Interval) else Interval.point(_like(i, items)) for i in items]
        return Interval.stack(items, dim)
    return torch.stack([_like(i, items) for i in items], dim)


def cat(items, dim: int = -1):
    items = list(items)
    if any(isinstance(i, LinearBounds) for i in items):
        return LinearBounds.cat(items, dim)
    if any(isinstance(i, Interval) for i in items):
        items = [i if isinstance(i, Interval) else Interval.point(_like(i, items)) for i in items]
        return Interval(
            torch.cat([i.lo for i in items], dim), torch.cat([i.hi for i in items], dim)
        )
    return torch.cat(items, dim)


def _like(v, items):
    if isinstance(v, Tensor):
        return v
    ref = next(i for i in items if isinstance(i, (Tensor, Interval)))
    ref = ref.lo if isinstance(ref, Interval) else ref
    return torch.full_like(ref, float(v))
