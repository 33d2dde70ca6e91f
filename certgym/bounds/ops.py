"""The ops namespace: math written once, run on tensors, Intervals and LinearBounds.

Holds the elementwise functions (`sin`, `cos`, `tanh`, `sigmoid`, `relu`, `leaky_relu`,
`clamp`, `minimum`, `maximum`, `abs`, `square`, `reciprocal`, `f32`) and the structural helpers
(`stack`, `cat`, `zeros_like`). Pose maps, transforms and the dynamics of every system are
written against this module, so the function that renders an image or steps a simulation is
the same function that is bounded:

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
"""

from __future__ import annotations

import torch
from torch import Tensor

from certgym.bounds.interval import Interval
from certgym.bounds.linear import DTYPE, LinearBounds
from certgym.bounds.relax import get_relaxation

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
    return _apply("clamp", v, min=min, max=max)


def minimum(v, c: float):
    return _apply("minimum", v, c=c)


def maximum(v, c: float):
    return _apply("maximum", v, c=c)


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
