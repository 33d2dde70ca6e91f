"""The reach loop: T verified steps over a union of cells, with splitting, merging and refining.

Holds `Trace` (the cells of every step of one run, with per-step counts), `run` (T steps from
given initial cells), `envelope` (the single-box run that every cell of a finer run is
intersected with) and `refine` (property-driven refinement of the initial partition).

One step (DESIGN §3.6, "reach sets as unions of cells"):
1. the policy is bounded on every cell; a cell whose action is undecided is bisected along the
   variable that most moves the undecided quantity (a logit difference's CROWN coefficient
   times the cell's width, plus a share of what the coefficients leave unexplained: see
   `Bounder.judge`), and its halves are bounded again, recursively, until each part is
   decided, `split_depth` cuts are spent or the cell budget would be exceeded (the most
   variable cells are cut first); a part left undecided but near deciding is bounded once
   more on a finer pixel grid (`ReachConfig.fine_cells`);
2. every part goes through the dynamics with each of its possible actions, each pair a
   successor cell (decided parts: one), from the part's states where the policy bounds allow
   that action (`Stepper.where_possible`);
3. successors are wrapped (periodic angles as arcs), clipped to the state's limits and to the
   enveloping single-box run, and re-rooted to boxes except in the symbolic mode;
4. above the budget K, the pairs whose hull grows least are merged.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from certgym.bounds import DTYPE
from certgym.reach.cells import Cells, arc_hull, bisect, clip, merge, wrap_angles
from certgym.reach.config import FINE_NEAR
from certgym.reach.step import Stepper, _replace, hull_widths
from certgym.utils import progress


@dataclass
class Trace:
    """The cells of steps 0..t of one run, and per step how many cells were split, merged
    and how many discrete actions were possible on average."""

    cells: list[Cells]
    splits: list[int] = field(default_factory=list)
    merges: list[int] = field(default_factory=list)
    possible: list[float] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)

    @property
    def steps(self) -> int:
        return len(self.cells) - 1

    def union(self, wrapped: tuple[int, ...], leaf: int | None = None) -> np.ndarray:
        """The box (arcs for wrapped variables) of each step's union of cells (optionally of
        one leaf's cells): (t + 1, n_x, 2)."""
        out = []
        for c in self.cells:
            lo, hi = c.lo, c.hi
            if leaf is not None:
                keep = c.leaf == leaf
                lo, hi = lo[keep], hi[keep]
            lo, hi = lo.numpy(), hi.numpy()
            box = np.stack([lo.min(0), hi.max(0)], -1)
            for k in wrapped:
                box[k] = arc_hull(lo[:, k], hi[:, k])
            out.append(box)
        return np.stack(out)


def _limits(system) -> tuple[torch.Tensor, torch.Tensor]:
    lo, hi = system.limit_arrays()
    return torch.as_tensor(lo, dtype=DTYPE), torch.as_tensor(hi, dtype=DTYPE)


def run(
    stepper: Stepper,
    cells0: Cells,
    horizon: int,
    *,
    mode: str,
    max_cells: int,
    split_depth: int,
    envelope: np.ndarray | None = None,
    guide: np.ndarray | None = None,
    deadline: float | None = None,
    desc: str = "reach",
    show: bool = True,
) -> Trace:
    """T steps from `cells0`; stops early at a step boundary past `deadline` (perf_counter).
    `guide` (T + 1, n_x, 2), the sampled states' hull per step, orders the cuts within the
    splitting's budget (`ReachConfig.cut_order="samples"`; None: by score)."""
    system, cfg = stepper.system, stepper.cfg
    wrapped = system.wrapped_index
    lim_lo, lim_hi = _limits(system)
    trace = Trace([cells0])
    bar = progress(range(1, horizon + 1), desc=desc, enabled=show and cfg.progress)
    for t in bar:
        if deadline is not None and time.perf_counter() > deadline:
            break
        cells = trace.cells[-1]
        t_step = time.perf_counter()
        # DECIDE, splitting undecided cells (within the depth and the evaluation cap)
        cap = cfg.split_evals * max_cells
        hull_next = None if guide is None else guide[t]  # the sampled states' at step t
        parts, dec, splits, evals = _decide(stepper, cells, split_depth, cap, hull_next)
        if dec.possible is not None:
            trace.possible.append(float(dec.possible.sum(1).double().mean()))
        # SUCCESSORS, wrapped, clipped, re-rooted, merged
        nxt = stepper.successors(parts, dec)
        nxt = wrap_angles(nxt, wrapped)
        nxt = clip(nxt, lim_lo, lim_hi, wrapped)  # (a wrapped angle's limits meet as arcs)
        if envelope is not None:
            e = torch.as_tensor(envelope[t], dtype=DTYPE)
            nxt = clip(nxt, e[:, 0], e[:, 1], wrapped)
        if mode != "symbolic":
            nxt = nxt.reroot()
        nxt, merges = merge(nxt, max_cells, wrapped)
        trace.cells.append(nxt)
        trace.splits.append(splits)
        trace.merges.append(merges)
        trace.seconds.append(time.perf_counter() - t_step)
        if hasattr(bar, "set_postfix"):
            bar.set_postfix(cells=nxt.batch, split=splits, merged=merges)
    return trace


def _outside(stepper: Stepper, cells: Cells, dec, idx: torch.Tensor, hull: np.ndarray):
    """(len(idx),) how far the successors of cells idx (one per possible action) reach out of
    `hull` (n_x, 2), the sampled states' hull at the next step: per successor, the distances
    out of it summed over the unwrapped variables in units of the hull's widths (of the
    successors' spread where the hull is flat); per cell, the most over its successors."""
    sub = dec[idx]
    nxt, owner = stepper.successors(cells[idx], sub), stepper.owners(sub)
    h = torch.as_tensor(hull, dtype=DTYPE)
    spread = nxt.hi.amax(0) - nxt.lo.amin(0)
    scale = torch.where(h[:, 1] > h[:, 0], h[:, 1] - h[:, 0], spread).clamp(min=1e-300)
    out = ((nxt.hi - h[:, 1]).clamp(min=0) + (h[:, 0] - nxt.lo).clamp(min=0)) / scale
    keep = torch.ones(out.shape[1], dtype=torch.bool)
    keep[list(stepper.system.wrapped_index)] = False
    res = torch.zeros(len(idx), dtype=DTYPE)
    return res.scatter_reduce(0, owner, out[:, keep].sum(1), reduce="amax")


def _decide(stepper: Stepper, cells: Cells, depth_max: int, cap: int, guide=None):
    """Bound the policy on every cell, bisecting undecided ones (each half first tries its
    parent's bounds over its own box) until decided, `depth_max` cuts deep, or `cap` parts
    evaluated in all (which cells are cut first: `ReachConfig.cut_order`, with `guide` the
    sampled states' hull (n_x, 2) at the next step, or None to rank by score alone). A cell
    left undecided that is near deciding gets one more try on the finer pixel grid
    `fine_cells` (and with `alpha="full"`, every one left undecided a try with full
    alpha-CROWN). Then, for discrete actions, the two halves of a cut that turned out to
    allow the very same actions are joined back into their parent (sound: every state of the
    parent lies in one of them). Returns the parts, their decisions, and the numbers of cuts
    and of parts evaluated."""
    rounds = []  # (cells, decision, cut mask) per depth
    todo, inherit, depth, total, cuts = cells, None, 0, 0, 0
    full = stepper.cfg.alpha == "full"
    fine = stepper.cfg.fine_cells if stepper.pol.kind == "discrete" else 0
    ref = hull_widths(cells.variables_box())  # every cut is judged against the step's whole set
    while True:
        dec = stepper.decide(todo, inherit, ref=ref)
        total += todo.batch
        can = dec.undecided & (depth < depth_max)
        room = (cap - total) // 2
        if int(can.sum()) > room:
            pri = torch.where(can, dec.score, -math.inf)
            if guide is not None and room > 0:
                # how far a cell's successors reach out of the sampled states' hull (branches
                # no trajectory takes, which widen every later box), in hull widths, plus its
                # score relative to the largest. On the main command and four neighbours of
                # it, the hull alone lost theta at split_evals 2 and 4 where the score alone
                # kept it; the sum was as tight as either or tighter on all five
                idx = can.nonzero()[:, 0]
                sc = dec.score[idx]
                out = _outside(stepper, todo, dec, idx, guide)
                pri[idx] = out + sc / sc.max().clamp(min=1e-300)
            order = torch.argsort(pri, descending=True)
            keep = torch.zeros_like(can)
            keep[order[: max(room, 0)]] = True
            can = can & keep
        # the last tries before a cell goes on with several actions: a finer pixel grid on
        # the near-decided ones, then (alpha="full") full alpha-CROWN on every one left
        if fine > stepper.cfg.cells:
            dec = _retry(stepper, todo, dec, ~can & (dec.near < FINE_NEAR), grid=fine, ref=ref)
        if full:
            dec = _retry(stepper, todo, dec, ~can, full_alpha=True, ref=ref)
        rounds.append((todo, dec, can))
        if not bool(can.any()):
            break
        cuts += int(can.sum())
        todo, inherit = bisect(todo[can], dec.dim[can]), dec[can].twice()
        depth += 1
    parts, decs = _collapse(rounds, discrete=dec.possible is not None)
    return parts, decs, cuts, total


def _retry(stepper: Stepper, cells: Cells, dec, where, **how):
    """`dec` with the undecided cells among `where` bounded again (`Stepper.decide` options
    `how`), each keeping the tighter of its two bounds."""
    idx = (dec.undecided & where).nonzero()[:, 0]
    if not len(idx):
        return dec
    return _replace(dec, idx, stepper.decide(cells[idx], dec[idx], **how))


def _collapse(rounds, discrete: bool):
    """The parts of a bisection tree to propagate: its leaves, except that (discrete actions)
    a cut whose halves allow the same actions is undone, bottom-up."""
    from certgym.reach.step import Decision

    # per round: which entries end as one part with `poss` (leaf), which are inner nodes
    R = len(rounds)
    leaf = [None] * R
    poss = [None] * R
    for r in range(R - 1, -1, -1):
        cells, dec, can = rounds[r]
        lf = ~can
        p = dec.possible.clone() if discrete else None
        if bool(can.any()) and discrete and r + 1 < R:
            idx = can.nonzero()[:, 0]
            m = len(idx)
            kids_leaf, kids_p = leaf[r + 1], poss[r + 1]
            a, b = torch.arange(m), torch.arange(m) + m
            same = kids_leaf[a] & kids_leaf[b] & (kids_p[a] == kids_p[b]).all(1)
            lf[idx[same]] = True
            p[idx[same]] = kids_p[a[same]]
        leaf[r], poss[r] = lf, p
    # emit top-down: a leaf whose parent is an inner node (or a root)
    out_cells, out_dec = [], []
    emit = leaf[0]
    for r in range(R):
        cells, dec, can = rounds[r]
        if bool(emit.any()):
            d = dec[emit]
            if discrete:
                d.possible = poss[r][emit]
            out_cells.append(cells[emit])
            out_dec.append(d)
        if r + 1 < R:
            inner = can & ~leaf[r]
            m = int(can.sum())
            # children of inner nodes: their positions among the cut cells, both halves
            cut_inner = inner[can]
            child = torch.cat([cut_inner, cut_inner])
            emit = child & leaf[r + 1]
            assert child.shape[0] == 2 * m
    return Cells.cat(out_cells), Decision.cat(out_dec)


def envelope(stepper: Stepper, cells0: Cells, horizon: int, deadline=None) -> np.ndarray:
    """The single-box `tight` run from the hull of `cells0` (today's single-box reach, with
    the run's pixel grids, `fine_cells` included; every finer run's cells are intersected with
    its boxes): (t + 1, n_x, 2)."""
    lo, hi = cells0.lo.amin(0, keepdim=True), cells0.hi.amax(0, keepdim=True)
    root = Cells.boxes(lo, hi, cells0.w_lo[:1], cells0.w_hi[:1], torch.zeros(1, dtype=torch.long))
    mode = stepper.cfg.mode
    stepper.cfg.mode = "tight" if mode == "symbolic" else mode
    try:
        tr = run(
            stepper,
            root,
            horizon,
            mode=stepper.cfg.mode,
            max_cells=1,
            split_depth=0,
            deadline=deadline,
            desc="reach (single box)",
        )
    finally:
        stepper.cfg.mode = mode
    return tr.union(stepper.system.wrapped_index)


def _excess(boxes: np.ndarray, props: dict, names, wrapped=()) -> float:
    """How far a leaf's boxes are from deciding the properties: summed over steps and
    properties, the part of the box outside the property's bounds, relative to its width (an
    arc of a wrapped angle past pi holds its part beyond pi as angles from -pi on, outside
    unless the property covers every angle, as `check.properties` reads it)."""
    total = 0.0
    for name, (a, b) in props.items():
        k = names.index(name)
        lo, hi = boxes[:, k, 0], boxes[:, k, 1]
        w = np.maximum(hi - lo, 1e-300)
        out = np.maximum(hi - b, 0.0) + np.maximum(a - lo, 0.0)
        frac = np.minimum(out / w, 1.0)
        if k in wrapped and not (a <= -math.pi and b >= math.pi):
            frac = np.where(hi > math.pi, np.maximum(frac, (hi - math.pi) / w), frac)
        total += float(np.sum(frac))
    return total


def refine(
    stepper: Stepper,
    box_lo: torch.Tensor,
    box_hi: torch.Tensor,
    horizon: int,
    k: int,
    props: dict,
    names,
    env_boxes: np.ndarray | None,
    deadline=None,
    guide: np.ndarray | None = None,
) -> tuple[list[Trace], list[tuple[np.ndarray, np.ndarray]], str]:
    """Property-driven refinement: start from the whole box; repeatedly halve the leaf whose
    boxes are farthest from the (undecided) properties, or the widest leaf without
    properties, along its widest initial variable (relative to the whole box), and rerun its
    halves inside the leaf's own boxes. Stops at k leaves, or once every property is verified
    on every leaf. Returns the leaves' traces, their initial boxes, and why it stopped."""
    cfg = stepper.cfg
    wrapped = stepper.system.wrapped_index
    per_leaf = max(1, cfg.max_cells // k)
    w0 = (box_hi - box_lo).clamp(min=1e-300)
    W, Wl = stepper.w_lo[None], stepper.w_hi[None]

    def go(lo, hi, parent):
        cells = Cells.boxes(lo[None], hi[None], W, Wl, torch.zeros(1, dtype=torch.long))
        return run(
            stepper,
            cells,
            horizon,
            mode=cfg.mode,
            max_cells=per_leaf,
            split_depth=cfg.split_depth,
            envelope=parent,
            guide=guide,
            deadline=deadline,
            show=False,
        )

    leaves = [(box_lo, box_hi, go(box_lo, box_hi, env_boxes))]
    why = f"{k} cells"
    bar = progress(range(k - 1), desc="refine", enabled=cfg.progress)
    for _ in bar:
        if deadline is not None and time.perf_counter() > deadline:
            why = "the time budget"
            break
        boxes = [tr.union(wrapped) for _, _, tr in leaves]
        if props:
            scores = [_excess(b, props, names, wrapped) for b in boxes]
            if max(scores) == 0.0:
                why = "every property verified"
                break
        else:
            ref = boxes[0][-1]
            scores = [
                float(
                    ((b[-1, :, 1] - b[-1, :, 0]) / np.maximum(ref[:, 1] - ref[:, 0], 1e-12)).sum()
                )
                for b in boxes
            ]
        i = int(np.argmax(scores))
        lo, hi, tr = leaves[i]
        rel = (hi - lo) / w0
        if float(rel.max()) <= 0:
            why = "the cells are points"
            break
        j = int(rel.argmax())
        mid = torch.clamp(0.5 * lo[j] + 0.5 * hi[j], lo[j], hi[j])
        a_hi, b_lo = hi.clone(), lo.clone()
        a_hi[j], b_lo[j] = mid, mid
        parent = tr.union(wrapped)
        leaves[i : i + 1] = [(lo, a_hi, go(lo, a_hi, parent)), (b_lo, hi, go(b_lo, hi, parent))]
    traces = [tr for _, _, tr in leaves]
    cells0 = [(lo.numpy(), hi.numpy()) for lo, hi, _ in leaves]
    return traces, cells0, why
