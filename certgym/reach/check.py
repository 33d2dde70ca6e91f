"""The sampled check of a reach run: the real closed loop, escapes, slackness and properties.

Holds `simulate` (roll sampled initial states through the real closed loop: the wrapper's own
renderer, the deployed policy, and the environment's own `step`, set to each state through the
`System`), `initial_samples` (the box's corners, then uniform points), `escapes` (trajectories
that leave every cell of some step), `slackness` (the paper's Eq. slack and the width ratio)
and `properties` (verified, violated with a counterexample, or unknown, with the step at which
the boxes left the property).

Samples are in the environment's own coordinates (Acrobot-v1's angles wrapped into [-pi, pi]).
Reach boxes of wrapped angles are arcs; to compare, a sampled angle is shifted into the frame
[lo, lo + 2 pi) of the arc it is compared with (`certgym.reach.cells.arc_frame`).
"""

from __future__ import annotations

import copy
import gc
import math
import pickle
import signal
import sys
import threading
import traceback
import warnings
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from functools import partial

import numpy as np
import torch

from certgym.reach.cells import arc_frame
from certgym.reach.deployed import Deployed

# Gymnasium's float64 step and the real-valued model the bounds hold for differ by rounding;
# a sampled state counts as inside a box within this absolute tolerance.
CHECK_TOL = 1e-9


def initial_samples(lo: np.ndarray, hi: np.ndarray, n: int, rng) -> np.ndarray:
    """The distinct corners of the box first, then uniform points; n in all (at least the
    corners)."""
    d = lo.shape[0]
    live = [j for j in range(d) if hi[j] > lo[j]]
    corners = []
    for bits in range(2 ** len(live)):
        c = lo.copy()
        for k, j in enumerate(live):
            if bits >> k & 1:
                c[j] = hi[j]
        corners.append(c)
    corners = np.array(corners)
    rest = max(n - len(corners), 0)
    return np.concatenate([corners, lo + rng.random((rest, d)) * (hi - lo)])[: max(n, len(corners))]


def _live_env(wrapper):
    """A private copy of the wrapper's inner environment to step from set states (so the
    caller's environment keeps its own state), or the inner environment itself when it cannot
    be copied."""
    inner = wrapper.unwrapped
    try:
        env = copy.deepcopy(inner)
    except Exception:  # noqa: BLE001 (an env that cannot be copied is stepped as it is)
        env = inner
    if getattr(env, "np_random", None) is None or getattr(env, "state", None) is None:
        try:
            env.reset(seed=0)
        except Exception:  # noqa: BLE001
            pass
    return env


def simulate(
    pol, system, wrapper, x0: np.ndarray, horizon: int, rng: np.random.Generator, show=False
):
    """Roll states x0 (N, n_x) through the real closed loop: the wrapper's renderer (with fresh
    nuisance draws at every step), the policy (`Deployed.act`, SB3's predict), and the
    environment's own `step`, set to each state with `system.set_state` and read with
    `system.get_state` (or all states at once with `system.step_batch` where the system has
    one and it takes this env). Returns the states (T + 1, N, n_x) in the environment's
    coordinates.

    The states go in chunks of at most `SIM_CHUNK`, whose arrays stay in the caches. With
    several torch threads, consecutive chunks form one group per thread, and each group runs
    its whole trajectories on its own core (the first on the calling thread, the others in
    forked processes where `_forkable`, else on threads of this process; one torch thread
    each; its own copy of the environment and of the policy, since SB3's `predict` keeps its
    distribution on the policy). An env that cannot be copied (the user's own) or a policy
    with a predict of its own keeps every state on the calling thread. Every state's image,
    action and next state are what one call on the whole batch gives, since each is a
    function of that state alone (the nuisance is drawn for all steps first, in the order
    the steps would draw it), so the grouping changes no result."""
    scene = wrapper.scene
    N = x0.shape[0]
    nuis = None
    if scene.nuisance_names:
        nuis_lo = np.array([scene.nuisance[k][0] for k in scene.nuisance_names])
        nuis_hi = np.array([scene.nuisance[k][1] for k in scene.nuisance_names])
        nuis = nuis_lo + rng.random((horizon, N, nuis_lo.size)) * (nuis_hi - nuis_lo)
    x0 = x0.astype(np.float64)
    threads = torch.get_num_threads()
    # enough chunks for every thread, where each keeps SIM_SPLIT states or more
    n_chunks = max(-(-N // SIM_CHUNK), min(threads, N // SIM_SPLIT), 1)
    edges = np.linspace(0, N, n_chunks + 1).round().astype(int)
    # each group's policy and env: copies and replicas on threads, the fork's own copies of
    # this one's in a child; either way, an env that cannot be copied (the user's own, which
    # may hold a connection) or a policy that cannot be replicated (a predict of its own,
    # whose side effects would be split) keeps every state on this thread
    n_groups = min(threads, n_chunks)
    forked = n_groups > 1 and _forkable()
    pols, envs = [pol], [_live_env(wrapper)]
    if envs[0] is wrapper.unwrapped or not getattr(pol, "shareable", lambda: False)():
        n_groups = 1
    elif forked:
        pols, envs = pols * n_groups, envs * n_groups
    else:
        try:
            for _ in range(1, n_groups):
                envs.append(_live_env(wrapper))
                pols.append(pol.replica())
        except Exception:  # noqa: BLE001 (one group is always possible)
            del envs[1:], pols[1:]
        n_groups = len(pols)
    at = np.linspace(0, n_chunks, n_groups + 1).round().astype(int)
    groups = [edges[a : b + 1] for a, b in zip(at[:-1], at[1:], strict=True)]

    stop = threading.Event()  # set by a group that fails: the others stop at their next step

    def roll(k: int, tick) -> np.ndarray | None:
        """Group k's trajectories (T + 1, n, n_x); `tick()` after each step; None once another
        group has failed."""
        a, b = groups[k][0], groups[k][-1]
        mine, live = pols[k], envs[k]
        spans = [slice(c - a, d - a) for c, d in zip(groups[k][:-1], groups[k][1:], strict=True)]
        # one array for the chunks' images in turn (each chunk's the array's first rows, so it
        # starts 64-byte aligned, as torch's own arrays do): a chunk's images are still in the
        # caches when the policy reads them, and the policy may centre them in place
        # (`Deployed.act(..., scratch=True)`), since they are rewritten next
        shape = wrapper.observation_space.shape
        buf = _aligned((max(s.stop - s.start for s in spans), *shape))
        act = partial(mine.act, scratch=True) if type(mine).act is Deployed.act else mine.act
        xs = [x0[a:b]]
        for t in range(horizon):
            if stop.is_set():
                return None
            x, w = xs[-1], None if nuis is None else nuis[t, a:b]
            acts = []
            for s in spans:
                o = buf[: s.stop - s.start]
                wrapper.observe(x[s], None if w is None else w[s], out=o)
                acts.append(np.array(act(o)))  # (a copy: o is rewritten next)
            xs.append(_step(system, live, x, np.concatenate(acts)))
            tick()
        return np.stack(xs)

    from certgym.utils import progress

    bar = progress(range(horizon), desc=f"sampled check ({N} trajectories)", enabled=show)
    steps = iter(bar)  # the bar follows the first group, which runs on this thread
    next(steps, None)  # (the bar's clock starts here, before the first step)

    def tick():
        next(steps, None)

    if n_groups == 1:
        parts = [roll(0, tick)]
    elif forked:
        parts = _roll_forked(roll, n_groups, tick)
    else:

        def guarded(k: int):  # a pool group: its error stops the others too
            try:
                return roll(k, lambda: None)
            except BaseException:
                stop.set()
                raise

        with _torch_threads(1), ThreadPoolExecutor(n_groups - 1) as pool:
            others = [pool.submit(guarded, k) for k in range(1, n_groups)]
            # an error (or Ctrl-C) here, also while waiting for the others, stops them at
            # their next step; an error there stops this group, and `result()` raises it
            try:
                parts = [roll(0, tick)] + [f.result() for f in others]
            except BaseException:
                stop.set()
                raise
    for _ in steps:  # the end of the loop, which a log's progress line reports
        pass
    return np.concatenate(parts, axis=1)


def _aligned(shape: tuple) -> np.ndarray:
    """An uninitialised float32 array of this shape starting at a multiple of 64 bytes."""
    n = int(np.prod(shape))
    raw = np.empty(n + 16, dtype=np.float32)
    at = (-raw.ctypes.data % 64) // 4
    return raw[at : at + n].reshape(shape)


def _forkable() -> bool:
    """Whether the groups but the first run in forked processes: `SIM_FORK`, on Linux (where
    fork is safe for NumPy and torch on the CPU), with CUDA not started (a forked child
    cannot use it), and not in a daemonic process (a multiprocessing pool's worker, which
    may not have children)."""
    import multiprocessing as mp

    return (
        SIM_FORK
        and sys.platform.startswith("linux")
        and "fork" in mp.get_all_start_methods()
        and not torch.cuda.is_initialized()
        and not mp.current_process().daemon
    )


def _roll_forked(roll, n_groups: int, tick) -> list:
    """Groups 1 .. n_groups - 1 of `simulate` in forked processes, group 0 on this thread;
    their trajectories in order.

    Why processes: the renderer and SB3's predict are hundreds of NumPy and torch calls per
    chunk, each of which lets go of Python's lock and takes it back; two threads hand the
    lock to each other at every one of them. Measured on CartPole 25 px, 2000 trajectories,
    T = 10, on a 2-core VM: one thread 0.15 to 0.18 s, two groups on threads 0.22 to 0.27 s
    (slower than one), forked 0.145 to 0.20 s. A fork costs a few milliseconds, and each
    page either process writes afterwards is copied once.

    A child inherits the states, the nuisance draws, the env and the policy as they are at
    the fork (its own copies: no replica is made), runs one torch thread, ignores Ctrl-C
    (the calling process decides) and sends back its trajectories or its error, which is
    raised here as soon as this thread's group reaches its next step (or once it is done).
    A child that dies without a word (a crash in user code, or a resource that does not
    survive a fork) has its group run again on this thread, with a warning. An error here,
    Ctrl-C included, terminates the children; once every group is back, this call kills them
    (they have nothing left to do) and returns without waiting for their exit."""
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("fork")
    kids, got = {}, {}  # group -> (process, our end of its pipe); group -> trajectories
    answered = False  # every group's trajectories are here

    def collect(k: int) -> None:
        """Group k's message (there is one, or the pipe is closed): its trajectories, or its
        error raised here, or (none: it died) its group run here."""
        proc, conn = kids[k]
        try:
            ok, value, trace, what = pickle.loads(conn.recv_bytes())
        except (EOFError, OSError):  # (it died without sending anything)
            proc.join(5.0)
            warnings.warn(
                f"simulate: the process of trajectory group {k} stopped without a result "
                f"(exit code {proc.exitcode}); running that group in this process",
                RuntimeWarning,
                stacklevel=2,
            )
            with _torch_threads(1):
                got[k] = roll(k, lambda: None)
            return
        if ok:
            got[k] = pickle.loads(value)
            return
        try:
            err = pickle.loads(value)
        except Exception:  # noqa: BLE001 (an error that pickles but does not unpickle)
            err = RuntimeError(what)
        raise err from _ChildTraceback(trace)

    def pending() -> list:
        return [k for k in kids if k not in got]

    def watched():  # this group's tick also picks up the children's results, errors first
        tick()
        for k in pending():
            if kids[k][1].poll():
                collect(k)

    try:
        with warnings.catch_warnings():
            # (Python 3.12+ warns about any fork of a process with threads; torch's OpenMP
            # pool is one, and the child runs no parallel region: one torch thread)
            warnings.filterwarnings("ignore", r"This process .* is multi-threaded", Warning)
            for k in range(1, n_groups):
                ours, theirs = ctx.Pipe(duplex=False)
                proc = ctx.Process(
                    target=_sim_child, args=(roll, k, theirs), name=f"certgym-sim-{k}", daemon=True
                )
                proc.start()
                theirs.close()
                kids[k] = (proc, ours)
        with _torch_threads(1):
            parts = [roll(0, watched)]
        while pending():  # whichever child answers first (its error comes at once)
            ready = wait([kids[k][1] for k in pending()])
            for k in pending():
                if kids[k][1] in ready:
                    collect(k)
        answered = True
        return parts + [got[k] for k in range(1, n_groups)]
    finally:
        for proc, conn in kids.values():
            conn.close()
            # once every group is here, each child has sent its trajectories (or died) and has
            # nothing left to do: it is killed (one held up on its way out, by a thread of the
            # user's code, would otherwise stay) and not waited for: its exit (the kernel
            # tearing down its copy of this process's memory) takes 10 to 15 ms;
            # multiprocessing reaps it at its next process start, or `active_children()`
            if answered:
                if proc.is_alive():
                    proc.kill()
                continue
            if proc.is_alive():  # (a child that ignores SIGTERM is killed)
                proc.terminate()
                proc.join(5.0)
            if proc.is_alive():
                proc.kill()
            proc.join()


class _ChildTraceback(Exception):
    """The traceback of an error raised in a forked child (as its cause in the parent)."""

    def __str__(self) -> str:
        return f"\n(in the sampled check's forked process)\n{self.args[0]}"


def _sim_child(roll, k: int, conn) -> None:
    """A forked child of `_roll_forked`: group k's trajectories, or its error, down the pipe,
    as (ok, pickled value, traceback, the error's type and message): an error that does not
    pickle, or whose pickle does not load, is still named in the parent."""
    gc.disable()  # (a collection would touch every object, copying the parent's heap pages)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # (the parent decides)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # (the parent's handler is not ours)
    torch.set_num_threads(1)
    try:
        msg = (True, pickle.dumps(roll(k, lambda: None), pickle.HIGHEST_PROTOCOL), None, None)
    except BaseException as err:  # noqa: BLE001 (raised in the parent, with this traceback)
        what, trace = f"{type(err).__name__}: {err}", traceback.format_exc()
        try:
            msg = (False, pickle.dumps(err, pickle.HIGHEST_PROTOCOL), trace, what)
        except Exception:  # noqa: BLE001 (an error that does not pickle)
            msg = (False, pickle.dumps(RuntimeError(what)), trace, what)
    conn.send_bytes(pickle.dumps(msg, pickle.HIGHEST_PROTOCOL))
    conn.close()


def _step(system, env, x: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """The environment's own step from every state x (n, n_x) with its action: all at once
    where `system.step_batch` takes this env, else one state at a time."""
    nxt = None if system.step_batch is None else system.step_batch(env, x, actions)
    if nxt is not None:
        return np.asarray(nxt, dtype=np.float64)
    discrete = system.action == "discrete"
    nxt = np.empty_like(x)
    for i in range(x.shape[0]):
        system.set_state(env, x[i])
        env.step(int(actions[i]) if discrete else actions[i])
        nxt[i] = system.get_state(env)
    return nxt


@contextmanager
def _torch_threads(n: int):
    """torch's intra-op threads set to n for the block, then given back."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


# States per chunk of the sampled check (measured on CartPole 25 px: the policy's cost per
# state at 1000 is half that at 2000, where its arrays no longer fit in the caches), and the
# fewest states a chunk is cut to so that every torch thread gets one
SIM_CHUNK = 1024
SIM_SPLIT = 256
# Whether the groups of a check on several threads run in forked processes where the
# platform allows (`_forkable`); False: on threads of this process
SIM_FORK = True


def _in_frames(samples: np.ndarray, boxes: np.ndarray, wrapped) -> np.ndarray:
    """samples (T + 1, N, n_x) with wrapped angles moved into each step's arc frame
    [lo - CHECK_TOL, lo - CHECK_TOL + 2 pi)."""
    s = samples.copy()
    for k in wrapped:
        s[:, :, k] = arc_frame(s[:, :, k], boxes[:, None, k, 0] - CHECK_TOL)
    return s


def escapes(cell_boxes: list, samples: np.ndarray, wrapped, chunk: int = 2048) -> np.ndarray:
    """Which sampled trajectories leave every cell of some step: (N,) booleans. A state is in a
    cell when each variable lies in the cell's interval (for wrapped angles: the angle, or it
    plus or minus 2 pi), within CHECK_TOL."""
    T1, N, n = samples.shape
    bad = np.zeros(N, dtype=bool)
    two_pi = 2 * np.pi
    for t in range(T1):
        b = torch.as_tensor(np.asarray(cell_boxes[t]))  # (K, n, 2)
        lo, hi = b[None, :, :, 0] - CHECK_TOL, b[None, :, :, 1] + CHECK_TOL
        for s in range(0, N, chunk):
            x = torch.as_tensor(samples[t, s : s + chunk])[:, None, :]  # (M, 1, n)
            ok = (x >= lo) & (x <= hi)  # (M, K, n)
            for k in wrapped:
                xk = x[..., k]
                for shift in (two_pi, -two_pi):
                    ok[..., k] |= (xk + shift >= lo[..., k]) & (xk + shift <= hi[..., k])
            bad[s : s + chunk] |= ~ok.all(-1).any(1).numpy()
    return bad


def slackness(boxes: np.ndarray, samples: np.ndarray, wrapped=()) -> tuple[list, list, list]:
    """The paper's Eq. slack per step, and the width ratio per step and variable.

    boxes (T + 1, n_x, 2), samples (T + 1, N, n_x). Upper slackness at step t is
    sum_k min_samples (hi[t, k] - x[t, k]); lower likewise with x - lo. The width ratio is the
    box's width over the samples' range (None where the samples do not spread). Wrapped
    angles are compared in their arc's frame.
    """
    samples = _in_frames(samples, boxes, wrapped)
    upper, lower, ratio = [], [], []
    for t in range(boxes.shape[0]):
        upper.append(float(np.sum(np.min(boxes[t, :, 1][None] - samples[t], axis=0))))
        lower.append(float(np.sum(np.min(samples[t] - boxes[t, :, 0][None], axis=0))))
        spread = samples[t].max(0) - samples[t].min(0)
        width = boxes[t, :, 1] - boxes[t, :, 0]
        ratio.append([float(w / r) if r > 0 else None for w, r in zip(width, spread, strict=True)])
    return upper, lower, ratio


def properties(
    props: dict,
    names,
    boxes: np.ndarray,
    samples: np.ndarray,
    x0: np.ndarray,
    horizon=None,
    wrapped=(),
    escapes: int = 0,
) -> list:
    """Each property {name: (lo, hi)} over steps 0..t: "verified" (every step's box inside),
    "violated" (a sampled trajectory leaves it; with the counterexample) or "unknown" (the
    box leaves it at step `lost_at`, and no sample does). A run stopped before `horizon` (a
    time budget) verifies nothing: its boxes inside the property up to the last step done give
    "unknown" with `verified_until`. Samples are in the environment's coordinates, boxes of
    wrapped angles (indices `wrapped`) are arcs: an arc [a, b] within pi holds the angles
    [a, b]; one passing pi holds [a, pi] and [-pi, b - 2 pi], so it lies inside [lo, hi] only
    where that covers all of [-pi, pi] (an arc [2.85, 3.19] is not inside (2.8, 4.0): it holds
    -3.1).

    Sets that `escapes` (> 0) sampled trajectories leave are not sound, so they verify
    nothing: what would be "verified" is "unknown" with `unsound` = that count (a model of the
    dynamics or the perception that differs from the real loop's, most often a System whose
    step is not the env's)."""
    done = boxes.shape[0] - 1
    horizon = done if horizon is None else horizon
    out = []
    for name, (lo, hi) in props.items():
        k = names.index(name)
        inside = (boxes[:, k, 0] >= lo) & (boxes[:, k, 1] <= hi)
        if k in wrapped:
            past = boxes[:, k, 1] > math.pi
            inside = np.where(past, (lo <= -math.pi) & (hi >= math.pi), inside)
        bad = (samples[:, :, k] < lo) | (samples[:, :, k] > hi)
        rec = {"variable": name, "bounds": [float(lo), float(hi)]}
        if bool(inside.all()) and done >= horizon and not escapes:
            rec["status"] = "verified"
        elif bad.any():
            t, i = map(int, np.argwhere(bad)[0])
            rec["status"] = "violated"
            rec["counterexample"] = {
                "initial_state": x0[i].tolist(),
                "step": t,
                "value": float(samples[t, i, k]),
            }
        else:
            rec["status"] = "unknown"
        if not bool(inside.all()):
            rec["lost_at"] = int(np.argmin(inside))
        elif done < horizon:
            rec["verified_until"] = done
        if escapes and rec["status"] == "unknown":
            rec["unsound"] = int(escapes)
        out.append(rec)
    return out
