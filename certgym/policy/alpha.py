"""alpha-CROWN: relaxation slopes chosen by gradient steps instead of by a fixed rule.

Holds `optimise`, which `certgym.policy.crown.crown` calls when `CrownConfig.alpha` is "final"
or "full". Offsets stay exact (the relaxation table computes them for any slope), so every
iterate is a sound bound, and the best bound seen per output row is kept: never looser than
CROWN.

- "final": one pair of slopes (lower, upper line) per output row and neuron, in the final pass.
- "full" (auto_LiRPA's optimised CROWN): also one pair per *pre-activation bound* and neuron of
  every earlier layer, so the intermediate bounds that set each relaxation tighten too. Each
  iterate recomputes the input bounds of every neuron CROWN left unstable with its own slopes
  (met with the tightest found so far, CROWN's at first; the other neurons' relaxations are
  exact whatever their bounds), then the final pass on them; the gradient of the summed final
  bound reaches every slope through those intermediate bounds (straight through the
  intersection). A (leaky) ReLU's upper line is the chord of the iterate's own bounds, not a
  free slope: the activation is convex, so the chord lies below every other valid upper line.

Slopes are kept within the range of the relaxation's derivatives on the initial input bounds
(for ReLU: [0, 1]), Adam runs at most `alpha_steps` iterations and stops early once the bound
has not improved by a relative 1e-4 for `patience` iterations.
"""

from __future__ import annotations

import torch
from torch import Tensor

from certgym.bounds import DTYPE, concrete


def _lower(A: Tensor, b: Tensor, box) -> Tensor:
    return concrete(A, b, box)[0]


def _slope_range(p, j: int):
    """The range of sensible slopes for activation j: its derivative over the input bounds
    (and the slopes CROWN chose)."""
    kl, _, ku, _ = p.lines_of(j)
    l, u = p.pre[j]
    rel = p.net.ops[j].relaxation
    d = [kl, ku]
    if hasattr(rel, "df"):
        d += [rel.df(l), rel.df(u), rel.df(0.5 * l + 0.5 * u)]
    d = torch.stack(d)
    return d.amin(0), d.amax(0)


def _params(p, acts: list[int], R: int):
    """Slopes (kl, ku) per row and neuron for the given activations, from CROWN's, and their
    clamping ranges: {j: ((kl, ku), (lo, hi))}, tensors (B, R, n_j)."""
    out = {}
    for j in acts:
        kl, _, ku, _ = p.lines_of(j)
        lo, hi = _slope_range(p, j)
        # A (leaky) ReLU with negative slope <= 1 is convex: every upper line valid on [l, u]
        # lies above the chord at l and u, so on all of [l, u]. Its upper line is therefore
        # the chord of the iterate's own bounds (None: `lines_with` takes it), not a slope.
        a = getattr(p.net.ops[j], "neg_slope", None)
        convex = a is not None and a <= 1.0
        kl = kl[:, None].expand(-1, R, -1).clone().requires_grad_(True)
        ku = None if convex else ku[:, None].expand(-1, R, -1).clone().requires_grad_(True)
        out[j] = ((kl, ku), (lo[:, None], hi[:, None]))
    return out


def _clamp_(params: dict) -> None:
    with torch.no_grad():
        for pair, (lo, hi) in params.values():
            for k in pair:
                if k is not None:
                    k.copy_(torch.minimum(torch.maximum(k, lo), hi))


def optimise(p, last: int, rows: Tensor, A0: Tensor, b0: Tensor, config):
    """Optimised slopes for the final pass (and, for "full", every intermediate pass); returns
    the best (A, b) per row."""
    box = p.inp.box
    ops = p.net.ops
    acts = [j for j, op in enumerate(ops) if not op.affine and j >= p.inp.fused]
    if not acts:
        return A0, b0
    R = rows.shape[1]
    final = _params(p, acts, R)
    inter: dict[int, dict] = {}  # start activation s -> params of the activations before it
    rows_of: dict[int, Tensor] = {}
    if config.alpha == "full":
        B = box.batch
        for s in acts:
            before = [j for j in acts if j < s]
            if not before:
                continue
            # only the neurons CROWN left unstable: the others' relaxations are exact whatever
            # their bounds, which stay CROWN's
            l, u = p.pre[s]
            need = ops[s].inexact(l, u)  # (B, n)
            count = need.sum(1)
            R = int(count.max()) if B else 0
            if R == 0:
                continue
            order = torch.argsort((~need).to(torch.int8), dim=1, stable=True)[:, :R]
            n = need.shape[1]
            onehot = torch.zeros(B, R, n, dtype=DTYPE, device=box.device)
            onehot.scatter_(2, order[..., None], 1.0)
            shape = ops[s - 1].out_shape if s >= 1 else p.net.input_shape
            start = torch.cat([onehot, -onehot], 1).reshape((B, 2 * R) + shape)
            rows_of[s] = (start, order, torch.gather(need, 1, order))
            inter[s] = _params(p, before, 2 * R)
    tensors = [
        t
        for par in [final, *inter.values()]
        for pair, _ in par.values()
        for t in pair
        if t is not None
    ]
    opt = torch.optim.Adam(tensors, lr=config.alpha_lr)
    best_A, best_b = A0.clone(), b0.clone()
    best_v = _lower(A0, b0, box)
    # Each iterate's intermediate bounds are met with the tightest so far (sound for every
    # iterate); a plain intersection would cut the gradient wherever those are the tighter and
    # let the slopes drift, so the gradient passes straight through to the iterate's own.
    init_pre = {j: (p.pre[j][0].clone(), p.pre[j][1].clone()) for j in acts}
    ref, stale = float(best_v.sum()), 0
    best_pre = dict(init_pre)
    for _ in range(config.alpha_steps):
        opt.zero_grad()
        pre = dict(init_pre)
        for s, par in inter.items():  # the starts in network order
            rows_s, order, mine = rows_of[s]
            R = order.shape[1]
            A, b = p.backward(s - 1, rows_s, {j: par[j][0] for j in par}, pre)
            low = _lower(A, b, box)
            l0, u0 = best_pre[s]
            l, u = low[:, :R], -low[:, R:]
            # met with the tightest bounds so far (CROWN's, then every iterate's: each is
            # sound) for their value, with the gradient of the iterate's own (straight
            # through), so the slopes keep being pulled toward tighter bounds
            l = l + (torch.maximum(l, l0.gather(1, order)) - l).detach()
            u = u + (torch.minimum(u, u0.gather(1, order)) - u).detach()
            # rows that only pad a cell up to the neediest cell's count keep their bounds, so
            # that a cell's bounds do not depend on its batch-mates
            l = torch.where(mine, l, l0.gather(1, order))
            u = torch.where(mine, u, u0.gather(1, order))
            pre[s] = (l0.scatter(1, order, l), u0.scatter(1, order, u))
            best_pre[s] = (l0.scatter(1, order, l.detach()), u0.scatter(1, order, u.detach()))
        A, b = p.backward(last, rows, {j: final[j][0] for j in acts}, pre)
        v = _lower(A, b, box)
        if not bool(torch.isfinite(v).all()):
            break
        better = v > best_v
        best_A = torch.where(better[..., None], A.detach(), best_A)
        best_b = torch.where(better, b.detach(), best_b)
        best_v = torch.maximum(best_v, v.detach())
        (-v.sum()).backward()
        opt.step()
        _clamp_(final)
        for par in inter.values():
            _clamp_(par)
        total = float(best_v.sum())
        if total > ref + 1e-4 * max(abs(ref), 1.0):
            ref, stale = total, 0
        else:
            stale += 1
            if stale >= config.patience:
                break
    return best_A, best_b
