"""`System`: what the verifier needs to know about an environment beyond its scene.

Holds `System` (the step function written with `certgym.bounds.ops`, the state names, the
action kind and the dynamics input of each discrete action, the angles the environment wraps,
the limits its state never leaves, and how to read and set the state of a live environment),
with the default state accessors `unwrapped_state` and `set_unwrapped_state`.

The step function is the one verified and the one compared with the real environment: the
sampled soundness check sets the environment's state with `set_state`, calls the environment's
own `step`, and reads the result with `get_state`, so an environment that is registered nowhere
can be verified as long as its state can be set.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

ACTION_KINDS = ("discrete", "box")


def unwrapped_state(env) -> np.ndarray:
    """`env.unwrapped.state` as a float64 vector (Gymnasium's classic-control envs)."""
    return np.asarray(env.unwrapped.state, dtype=np.float64).reshape(-1)


def set_unwrapped_state(env, x) -> None:
    """Set `env.unwrapped.state` to the vector x, and forget a finished episode (CartPole-v1
    warns when `step` is called after termination)."""
    u = env.unwrapped
    u.state = np.array(x, dtype=np.float64)
    if hasattr(u, "steps_beyond_terminated"):
        u.steps_beyond_terminated = None


@dataclass(frozen=True, kw_only=True)
class System:
    """The dynamics of an environment, as the verifier sees them.

    Args:
        name: a label for reports.
        state_names: names of the state vector's components, in the environment's order (the
            scene's `state_names`).
        step: `step(x, u) -> x'` on states of shape (B, n_x) and inputs of shape (B,), written
            with `certgym.bounds.ops` and arithmetic only, so that it runs on tensors, Intervals
            and LinearBounds. It must compute what the environment's own `step` computes.
        action: "discrete" (the policy outputs logits; action index a feeds `inputs[a]` to
            `step`) or "box" (the policy outputs the action, fed to `step` as it is).
        inputs: for discrete actions, the dynamics input of each action index.
        wrapped: names of the angles the environment wraps into [-pi, pi] after each step
            (Acrobot-v1's). The verifier reports them in the same coordinates.
        limits: {state name: (lo, hi)}: bounds the environment's state never leaves (velocity
            clips, for example); reach boxes are intersected with them.
        get_state: `get_state(env) -> vector`; default `env.unwrapped.state`.
        set_state: `set_state(env, vector)`; default sets `env.unwrapped.state`.
        step_batch: optional `step_batch(env, states (N, n_x), actions (N, ...)) -> states
            (N, n_x)`: `env`'s own step code for many states at once (Gymnasium's vectorised
            CartPole, for instance), or None where it cannot reproduce `env`. `env` is the
            sampled check's copy of the wrapper's inner env; without a batch step the check
            steps it one state at a time.
        gym_id: the Gymnasium id, when there is one (reports only; nothing is looked up).

    Example:
        >>> from certgym.bounds import ops
        >>> def step(x, u):  # a damped point mass pushed left or right
        ...     pos, vel = x[:, 0], x[:, 1]
        ...     vel = ops.clamp(0.9 * vel + 0.1 * u, -1.0, 1.0)
        ...     return ops.stack([pos + 0.1 * vel, vel], -1)
        >>> s = System(name="mass", state_names=("pos", "vel"), step=step, action="discrete",
        ...            inputs=(-1.0, 1.0), limits={"vel": (-1.0, 1.0)})
        >>> s.index("vel"), s.action_input(1)
        (1, 1.0)
    """

    name: str
    state_names: tuple[str, ...]
    step: Callable
    action: str
    inputs: tuple[float, ...] = ()
    wrapped: tuple[str, ...] = ()
    limits: dict = field(default_factory=dict)
    get_state: Callable = unwrapped_state
    set_state: Callable = set_unwrapped_state
    step_batch: Callable | None = None
    gym_id: str | None = None

    def __post_init__(self):
        def put(k, v):
            object.__setattr__(self, k, v)

        if not isinstance(self.name, str) or not self.name:
            raise TypeError(f"System: name must be a non-empty string, got {self.name!r}")
        if isinstance(self.state_names, str) or not all(
            isinstance(n, str) for n in self.state_names
        ):
            raise TypeError(
                f"System {self.name!r}: state_names must be a sequence of strings, got "
                f"{self.state_names!r}"
            )
        names = tuple(self.state_names)
        if not names or len(set(names)) != len(names):
            raise ValueError(
                f"System {self.name!r}: state_names must be distinct and non-empty, got {names}"
            )
        put("state_names", names)
        for k in ("step", "get_state", "set_state"):
            if not callable(getattr(self, k)):
                raise TypeError(
                    f"System {self.name!r}: {k} must be callable, got {getattr(self, k)!r}"
                )
        if self.step_batch is not None and not callable(self.step_batch):
            raise TypeError(
                f"System {self.name!r}: step_batch must be callable or None, got "
                f"{self.step_batch!r}"
            )
        if self.action not in ACTION_KINDS:
            raise ValueError(
                f"System {self.name!r}: action must be one of {ACTION_KINDS}, got {self.action!r}"
            )
        try:
            inputs = tuple(float(u) for u in self.inputs)
        except (TypeError, ValueError):
            raise TypeError(
                f"System {self.name!r}: inputs must be numbers, got {self.inputs!r}"
            ) from None
        if self.action == "discrete" and len(inputs) < 2:
            raise ValueError(
                f"System {self.name!r}: discrete actions need the dynamics input of each action "
                f"(at least two), got inputs={self.inputs!r}"
            )
        if self.action == "box" and inputs:
            raise ValueError(
                f"System {self.name!r}: inputs are for discrete actions; a box action is fed to "
                f"step as it is (got inputs={self.inputs!r})"
            )
        if not all(math.isfinite(u) for u in inputs):
            raise ValueError(f"System {self.name!r}: inputs must be finite, got {inputs}")
        put("inputs", inputs)
        wrapped = (self.wrapped,) if isinstance(self.wrapped, str) else tuple(self.wrapped)
        bad = [w for w in wrapped if w not in names]
        if bad:
            raise ValueError(
                f"System {self.name!r}: wrapped angles {bad} are not state components {names}"
            )
        put("wrapped", wrapped)
        limits = {}
        for k, v in dict(self.limits or {}).items():
            if k not in names:
                raise ValueError(
                    f"System {self.name!r}: limits for {k!r}, which is not a state component "
                    f"{names}"
                )
            try:
                lo, hi = (float(t) for t in v)
            except (TypeError, ValueError):
                raise ValueError(
                    f"System {self.name!r}: limits[{k!r}] must be (lo, hi), got {v!r}"
                ) from None
            if math.isnan(lo) or math.isnan(hi) or lo > hi:
                raise ValueError(
                    f"System {self.name!r}: limits[{k!r}] must be (lo, hi) with lo <= hi, got {v!r}"
                )
            limits[k] = (lo, hi)
        put("limits", limits)

    @property
    def n_x(self) -> int:
        return len(self.state_names)

    def index(self, name: str) -> int:
        """Position of a state component."""
        try:
            return self.state_names.index(name)
        except ValueError:
            raise ValueError(
                f"System {self.name!r}: unknown state variable {name!r}; variables are "
                f"{self.state_names}"
            ) from None

    @property
    def wrapped_index(self) -> tuple[int, ...]:
        return tuple(self.index(w) for w in self.wrapped)

    def action_input(self, a: int) -> float:
        """The dynamics input of discrete action a."""
        return self.inputs[a]

    def limit_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) per state component from `limits` (unbounded elsewhere; wrapped angles are
        handled as arcs by the reach loop)."""
        lo = np.full(self.n_x, -np.inf)
        hi = np.full(self.n_x, np.inf)
        for k, (a, b) in self.limits.items():
            j = self.index(k)
            lo[j], hi[j] = a, b
        return lo, hi
