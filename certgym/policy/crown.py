"""CROWN through policy networks whose input is given as linear bounds (the paper's modified
CROWN, Theorem lirpa; DESIGN §3.4).

Holds `CrownConfig`, `crown` (bounds of C @ f(x) as LinearBounds in the box variables) and
`ibp` (interval propagation, the baseline); the layers are in `certgym.policy.layers`, the
input and its substitution in `certgym.policy.inputs`, and alpha-CROWN in
`certgym.policy.alpha`.

The input is `ObservationBounds` (sparse, from the perception stage) or dense `LinearBounds`.
A sparse input is fused with the first Linear layer (and any Flatten/Affine before it), so
only the columns of its weight that belong to bounded features are touched. With `outer`, the
input's own box variables v are themselves bounded linearly in other variables z (a symbolic
reach cell: the state, linear in the cell's initial states): every backward pass then
substitutes those bounds at the very end, by the signs of the summed coefficients, and the
result is linear in z.

Backward CROWN from an output (or a layer's pre-activations) keeps a matrix Lambda of
coefficients and walks back through the layers: a linear layer maps Lambda to Lambda W and adds
Lambda b to the offset; an activation is replaced by its relaxation lines from the table in
`certgym.bounds.relax`, the lower line where Lambda is positive and the upper one where it is
negative. At the input, Lambda @ x is bounded by substituting the input's *linear* bounds in the
box variables z, again by the sign of Lambda, which leaves an affine function of z: nothing is
concretised before the dynamics. Pre-activation bounds of every activation come from the same
backward pass started at that layer, intersected with interval propagation, so they are never
looser than IBP. Upper bounds are lower bounds of -C.

The specification C is folded into the network's trailing affine layers before any interval
is taken: the interval part of the result is that of `(C W) h + C b` over the last hidden
layer's interval h, never looser than C applied to the logits' interval.

Rounding. Every backward pass carries, beside Lambda and the offset, a bound on what float64
rounding can have lost: a product `Lambda W` with n-term dot products is within gamma_n
|Lambda| |W| of the exact one (Higham, Lemma 3.1, for any summation order), and its effect on
the bound is at most gamma_n |Lambda| (|W| m), where m bounds the layer input's magnitude (from
the intervals computed front to back); likewise for the offsets, the relaxation lines, the
input substitution and the outer composition. That bound is subtracted from the offset, so the
returned affine functions bound the exact real-valued network.

The verified function is the real-valued network with the deployed (float32) weights converted
to float64, or, for a `Network(..., float32=True)` (the reach loop's), the module's float32
forward pass: each op's float32 result is its exact result plus an error within `Op.f32_err`
of the op's input magnitude, so every backward pass also takes |Lambda| f32_err at each op's
output off its offset (folded into the activation's lines like the float64 term of the op
before it), and every interval, the pre-activation bounds included, is widened by it. The
relaxations then hold at the float32 pre-activations, and the bounds hold for what the
deployed float32 network computes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from certgym.bounds import DTYPE, LinearBounds, concrete
from certgym.bounds.rounding import down, up
from certgym.policy.inputs import _INF, _U, _absdot, _Input, _mag
from certgym.policy.layers import Network, gamma


@dataclass
class CrownConfig:
    """Options of `crown`.

    alpha: "off" (CROWN), "final" (alpha-CROWN: the relaxation slopes of the final pass
        optimised by gradient steps) or "full" (the slopes behind every layer's pre-activation
        bounds optimised too, as auto_LiRPA's optimised CROWN does); True means "final".
    alpha_steps, alpha_lr: at most this many Adam iterations, and their learning rate.
    patience: alpha-CROWN stops once the bound has not improved by a relative 1e-4 for this
        many iterations.
    chunk: how many neurons' pre-activation bounds one backward pass computes (memory).
    fold: fold the specification C into the trailing affine layers for the interval part.
    intermediate: where the backward passes for pre-activation bounds end: "input" (at the
        network input, by the signs per input feature: tightest) or "first" (at the first
        layer's own linear bounds, by the signs per neuron: much cheaper for wide sparse
        inputs, a little looser). The final pass always ends at the input.
    """

    alpha: bool | str = False
    alpha_steps: int = 30
    alpha_lr: float = 0.1
    patience: int = 5
    chunk: int = 512
    fold: bool = True
    intermediate: str = "input"

    def __post_init__(self):
        if self.alpha is True or self.alpha is False:
            self.alpha = "final" if self.alpha else "off"
        if self.alpha not in ("off", "final", "full"):
            raise ValueError(
                f"CrownConfig: alpha must be 'off', 'final' or 'full', got {self.alpha!r}"
            )
        if self.intermediate not in ("input", "first"):
            raise ValueError(
                f"CrownConfig: intermediate must be 'input' or 'first', got {self.intermediate!r}"
            )


def _concrete_lower(A: Tensor, b: Tensor, box) -> Tensor:
    return concrete(A, b, box)[0]


class _Pass:
    """State shared by the backward passes of one `crown` call: the pre-activation bounds, the
    relaxation lines, and per op the magnitude bounds its rounding terms need."""

    def __init__(self, net: Network, inp: _Input):
        self.net, self.inp = net, inp
        self.pre: dict[int, tuple[Tensor, Tensor]] = {}  # op index -> bounds of its input
        self.lines: dict[int, tuple[Tensor, Tensor, Tensor, Tensor]] = {}
        self.ivs: dict[int, tuple[Tensor, Tensor]] = {}  # op index -> interval of its input
        self.vabs: dict[int, Tensor] = {}  # affine op -> |W| m + |b|, (B, *out_shape)
        self.mag: dict[int, Tensor] = {}  # activation -> |input| bound, (B, n)
        self.pre_err: dict[int, Tensor] = {}  # activation -> rounding of the op before, (B, n)
        # op -> |float32 result - exact result| bound at its output, (B, *out_shape)
        # (float32 networks; for an affine op also added to `vabs_err`)
        self.f32: dict[int, Tensor] = {}
        self.vabs_err: dict[int, Tensor] = {}  # affine op -> its rounding per unit of |Lambda|
        self.out: tuple[Tensor, Tensor] | None = None  # interval of the network's output

    def record(self, j: int, lo: Tensor, hi: Tensor) -> None:
        """The interval of op j's input, and the magnitude terms derived from it."""
        op = self.net.ops[j]
        self.ivs[j] = (lo, hi)
        m = _mag(lo, hi)
        if self.net.float32:
            e = op.f32_err(m)
            if e is not None:
                self.f32[j] = e.expand((m.shape[0],) + op.out_shape)
        if not op.affine:
            self.mag[j] = m.reshape(m.shape[0], -1)
            # the rounding of the op just before (per unit of |Lambda| at its output), folded
            # into this activation's lines in every pass that crosses it
            B = m.shape[0]
            if j == self.inp.fused and self.inp.fused:
                self.pre_err[j] = self.inp.lam_err
            elif j - 1 in self.vabs_err:
                self.pre_err[j] = self.vabs_err[j - 1].reshape(B, -1)
        elif not op.exact:
            self.vabs[j] = op.forward_abs(m) + op.bias_abs()
            self.vabs_err[j] = gamma(op.terms) * self.vabs[j]
            if j in self.f32:
                self.vabs_err[j] = self.vabs_err[j] + self.f32[j]

    def widen(self, j: int, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
        """Op j's output interval [lo, hi] widened by its float32 error (float32 networks)."""
        e = self.f32.get(j)
        if e is None:
            return lo, hi
        return down(lo - e), up(hi + e)

    def lines_of(self, j: int):
        if j not in self.lines:
            l, u = self.pre[j]
            self.lines[j] = self.net.ops[j].lines(l, u)
        return self.lines[j]

    def back(self, k: int, C: Tensor, stop: int, slopes=None, pre=None):
        """Walk C (B, c, *out_shape of op k) back to the input of op `stop`: returns (Lambda,
        offset, rounding bound, whether the rounding of the op before `stop` is included).
        `slopes` {j: (kl, ku)} overrides relaxation slopes, fitted on `pre` {j: (l, u)} when
        given (alpha-CROWN).

        An activation's Lambda is `lp kl + ln ku` with lp >= 0 >= ln of disjoint supports, so
        |Lambda| = lp |kl| - ln |ku| exactly; every rounding term proportional to |Lambda|
        (the product's own, and that of the affine op before, `pre_err`) therefore folds into
        two vectors applied to lp and ln, with no pass over |Lambda|."""
        lam = C
        off = torch.zeros(C.shape[:2], dtype=DTYPE, device=C.device)
        err = torch.zeros_like(off)
        folded = False  # the rounding of the next op down is already in err
        for j in range(k, stop - 1, -1):
            op = self.net.ops[j]
            if op.affine:
                if op.exact:
                    lam = op.back(lam)
                    continue
                t = op.bias(lam)
                off = off + t
                with torch.no_grad():  # (rounding terms: no gradient for alpha-CROWN)
                    if not folded:
                        err = err + _absdot(lam, self.vabs_err[j])
                    err = err + 2 * _U * off.abs()
                lam = op.back(lam)
                folded = False
                continue
            flat = lam.reshape(lam.shape[:2] + (-1,))
            if slopes is not None and j in slopes:
                l, u = (pre or self.pre)[j]
                kl, bl, ku, bu = op.lines_with(l[:, None], u[:, None], slopes[j])
            elif pre is not None and j in pre:
                l, u = pre[j]
                kl, bl, ku, bu = (t[:, None] for t in op.lines(l, u))
            else:
                kl, bl, ku, bu = (t[:, None] for t in self.lines_of(j))
            lp, ln = flat.clamp(min=0), flat.clamp(max=0)
            # lp kl + ln ku: one of the two products is exactly 0 at every entry, so the
            # multiply-add gives the same floats
            new = (lp * kl).addcmul_(ln, ku)
            n = flat.shape[-1]
            g, mag = gamma(n + 2), self.mag[j][:, None]
            pe = self.pre_err.get(j)
            with torch.no_grad():
                vl = g * bl.abs() + _U * kl.abs() * mag
                vu = g * bu.abs() + _U * ku.abs() * mag
                if pe is not None:
                    vl = vl + kl.abs() * pe[:, None]
                    vu = vu + ku.abs() * pe[:, None]
                if j in self.f32:  # the activation's own float32 error, at |Lambda|
                    e = self.f32[j].reshape(vl.shape[0], 1, -1)
                    vl, vu = vl + e, vu + e
            if bl.shape[1] == vl.shape[1] == bu.shape[1] == vu.shape[1] == 1:
                # lines shared by every row: the offset's and the rounding's sums over the
                # neurons as two products with two columns each (n-term sums in another
                # order: the same gamma_(n + 2) bounds hold, for any order)
                sp = torch.bmm(lp, torch.stack([bl[:, 0], vl[:, 0]], -1))
                sn = torch.bmm(ln, torch.stack([bu[:, 0], vu[:, 0]], -1))
                off = off + sp[..., 0] + sn[..., 0]
                err = err + sp[..., 1] - sn[..., 1] + 2 * _U * off.abs()
            else:  # per-row slopes (alpha-CROWN)
                off = off + (lp * bl).sum(-1) + (ln * bu).sum(-1)
                with torch.no_grad():
                    err = err + (lp * vl).sum(-1) - (ln * vu).sum(-1) + 2 * _U * off.abs()
            folded = pe is not None
            lam = new.reshape(lam.shape)
        return lam, off, err, folded

    def backward(self, k: int, C: Tensor, slopes: dict | None = None, pre=None, shallow=False):
        """Lower bound of C . (output of op k) as an affine function (A, b) of z, with every
        rounding loss already taken off b."""
        lam, off, err, folded = self.back(k, C, self.inp.fused, slopes, pre)
        A, b, e = self.inp.substitute(lam, shallow, folded)
        b = b + off
        with torch.no_grad():
            total = (err + e) * (1.0 + 8 * _U) + 4 * _U * b.abs() + 1e-300
        return A, b - total


def ibp(net: Network, x) -> list[tuple[Tensor, Tensor]]:
    """Interval bounds of every op's output (index i: output of op i), from an input's
    concrete bounds."""
    inp = x if isinstance(x, _Input) else _Input(x, net)
    lo, hi = inp.intervals()
    out: list = [None] * len(net.ops)  # ops fused into the input have no own bounds...
    if inp.fused:
        out[inp.fused - 1] = (lo, hi)  # ...except the fused Linear's output
    for i in range(inp.fused, len(net.ops)):
        e = net.ops[i].f32_err(_mag(lo, hi)) if net.float32 else None
        lo, hi = net.ops[i].interval(lo, hi)
        if e is not None:  # (the float32 forward pass, as `_Pass.widen`)
            lo, hi = down(lo - e), up(hi + e)
        out[i] = (lo, hi)
    return out


def _crown_layer(p: _Pass, k: int, chunk: int, shallow=False, need=None):
    """Concrete CROWN bounds of op k's output neurons, (B, *shape) each, computed `chunk`
    neurons (times two: lower and upper) per backward pass. With `need` (B, n), only those
    neurons of each cell are bounded (their rows gathered per cell, as many per cell as the
    neediest cell has); the others get (-inf, inf), which the caller's interval intersection
    leaves to IBP, so that a cell's bounds are the same in any batch."""
    box = p.inp.box
    B = box.batch
    shape = p.net.ops[k].out_shape if k >= 0 else p.net.input_shape
    n = math.prod(shape)
    if need is not None:
        count = need.sum(1)
        R = int(count.max()) if B else 0
        lo = torch.full((B, n), -_INF, dtype=DTYPE, device=box.device)
        hi = torch.full((B, n), _INF, dtype=DTYPE, device=box.device)
        if R == 0:
            return lo.reshape((B,) + shape), hi.reshape((B,) + shape)
        # each cell's needed neurons first; the rest of its R rows are other (distinct)
        # neurons, computed and dropped
        order = torch.argsort((~need).to(torch.int8), dim=1, stable=True)[:, :R]
        for s in range(0, R, chunk):
            e = min(R, s + chunk)
            idx = order[:, s:e]  # (B, m)
            rows = torch.zeros(B, e - s, n, dtype=DTYPE, device=box.device)
            rows.scatter_(2, idx[..., None], 1.0)
            rows = torch.cat([rows, -rows], 1).reshape((B, 2 * (e - s)) + shape)
            A, b = p.backward(k, rows, shallow=shallow)
            low = _concrete_lower(A, b, box)
            # only the cell's own needed neurons: the others' rows (padding up to the
            # neediest cell's count) would tighten a cell by what its batch-mates need, and
            # make its bounds depend on the batch it was cut into
            mine = torch.gather(need, 1, idx)
            lo.scatter_(1, idx, torch.where(mine, low[:, : e - s], -_INF))
            hi.scatter_(1, idx, torch.where(mine, -low[:, e - s :], _INF))
        return lo.reshape((B,) + shape), hi.reshape((B,) + shape)
    los, his = [], []
    for s in range(0, n, chunk):
        e = min(n, s + chunk)
        eye = torch.zeros(e - s, n, dtype=DTYPE, device=box.device)
        eye[torch.arange(e - s), torch.arange(s, e)] = 1.0
        rows = torch.cat([eye, -eye]).reshape((2 * (e - s),) + shape)
        A, b = p.backward(k, rows.expand((B,) + rows.shape), shallow=shallow)
        low = _concrete_lower(A, b, box)
        los.append(low[:, : e - s])
        his.append(-low[:, e - s :])
    return torch.cat(los, 1).reshape((B,) + shape), torch.cat(his, 1).reshape((B,) + shape)


def _spec_interval(p: _Pass, rows: Tensor) -> Tensor:
    """Lower bounds of rows . (network output) from intervals alone, with the rows folded into
    the trailing affine layers first: Lambda is walked back to the input of the first of them
    and bounded over that input's interval. (B, R)."""
    ops = p.net.ops
    last = len(ops) - 1
    stop = last + 1
    while stop - 1 >= p.inp.fused and ops[stop - 1].affine:
        stop -= 1
    if stop == last + 1:  # the network ends with an activation: its output interval
        lo, hi = p.out
        lam, off, err = rows, 0.0, 0.0
    else:
        lam, off, err, _ = p.back(last, rows, stop)
        lo, hi = p.ivs[stop] if stop in p.ivs else p.inp.intervals()
    B, R = lam.shape[:2]
    flat = lam.reshape(B, R, -1)
    lo, hi = lo.reshape(B, -1, 1), hi.reshape(B, -1, 1)
    v = torch.bmm(flat.clamp(min=0), lo)[..., 0] + torch.bmm(flat.clamp(max=0), hi)[..., 0]
    n = flat.shape[-1]
    v = v + off
    pad = gamma(n + 3) * _absdot(lam, _mag(lo, hi)[..., 0]) + err + 4 * _U * v.abs() + 1e-300
    if stop == last + 1:  # rows that pick one output (+-1 at one place) select it exactly
        pick = (flat.abs().sum(-1) == 1) & ((flat != 0).sum(-1) == 1)
        pad = torch.where(pick, 0.0, pad)
    return v - pad


def crown(
    net: Network,
    x,
    C: Tensor | None = None,
    config: CrownConfig | None = None,
    outer: LinearBounds | None = None,
    prior: tuple[Tensor, Tensor] | None = None,
    keep: bool = False,
) -> LinearBounds | tuple[LinearBounds, tuple[Tensor, Tensor]]:
    """Bounds of `C @ net(x)` as LinearBounds (B, c) in the box variables.

    Args:
        net: the `Network`.
        x: the input, as `ObservationBounds` (sparse, from the perception stage) or
            `LinearBounds` of shape (B, *input_shape) or (B, prod(input_shape)).
        C: specification matrix (c, n_out) or (B, c, n_out); the identity by default. Rows
            such as e_i - e_j give bounds on logit differences directly.
        config: `CrownConfig` (alpha-CROWN, folding and memory options).
        outer: LinearBounds (B, d) of the input box's d variables in other variables; the
            result is then linear in those (over `outer.box`).
        prior: known bounds of every activation's input, (lo, hi) each (B, N) (the
            activations in order, each flattened; what `keep` returns), valid at every input
            the result must hold for (for the reach loop: the real observations of the
            cell's states), such as those kept on a cell that holds this one (the cell a
            bisection cut it from: its bounds hold at all of its states' observations, though
            the pixel bounds of the two differ). The result then holds at those inputs.
            They are intersected with this call's intervals before each layer's CROWN pass,
            so a neuron they already show stable (whose relaxation is the activation itself)
            needs no pass, and every activation's bounds lie inside the prior's.
        keep: also return the activations' input bounds in that form: (bounds, (lo, hi)).
    """
    config = config or CrownConfig()
    inp = _Input(x, net, outer)
    box = inp.box
    B = box.batch
    n_out = math.prod(net.output_shape)
    if C is None:
        C = torch.eye(n_out, dtype=DTYPE, device=box.device)
    C = torch.as_tensor(C, dtype=DTYPE, device=box.device)
    given = tuple(C.shape)
    if C.ndim == 2:
        C = C.expand(B, -1, -1)
    if C.ndim != 3 or C.shape[0] != B or C.shape[-1] != n_out:
        raise ValueError(
            f"crown: C must be (c, {n_out}) or ({B}, c, {n_out}) for {n_out} outputs and batch "
            f"{B}, got {given}"
        )
    p = _Pass(net, inp)
    acts = [j for j in range(inp.fused, len(net.ops)) if not net.ops[j].affine]
    sizes = [math.prod(net.ops[j].in_shape) for j in acts]
    if prior is not None:
        want = (B, sum(sizes))
        if len(prior) != 2 or any(tuple(t.shape) != want for t in prior):
            got = [tuple(t.shape) for t in prior] if isinstance(prior, tuple) else type(prior)
            raise ValueError(
                f"crown: prior must be (lo, hi), each {want} (batch, activations' inputs): "
                f"got {got}"
            )
        lo_p, hi_p = (t.split(sizes, 1) for t in prior)
        prior = {j: (a, b) for j, a, b in zip(acts, lo_p, hi_p, strict=True)}
    # Front to back: interval propagation, where each activation's input bounds are first
    # tightened by a CROWN pass started at that layer (so they are never looser than IBP).
    cur = inp.intervals()  # the input of op `fused`
    for j in range(inp.fused, len(net.ops)):
        op = net.ops[j]
        if not op.affine:
            if prior is not None:
                lo, hi = (
                    t.to(device=cur[0].device, dtype=cur[0].dtype).reshape(cur[0].shape)
                    for t in prior[j]
                )
                cur = (torch.maximum(cur[0], lo), torch.minimum(cur[1], hi))
            # only neurons whose relaxation on the interval so far is inexact need CROWN
            need = op.inexact(cur[0], cur[1]).reshape(B, -1)
            lo, hi = _crown_layer(p, j - 1, config.chunk, config.intermediate == "first", need)
            cur = (
                torch.maximum(cur[0], lo.reshape(cur[0].shape)),
                torch.minimum(cur[1], hi.reshape(cur[1].shape)),
            )
            p.pre[j] = (cur[0].reshape(B, -1), cur[1].reshape(B, -1))
        p.record(j, *cur)
        cur = p.widen(j, *op.interval(*cur))
    p.out = cur
    # the final pass on [C; -C]
    c = C.shape[1]
    rows = torch.cat([C, -C], 1).reshape((B, 2 * c) + net.output_shape)
    last = len(net.ops) - 1
    A, b = p.backward(last, rows)
    if config.alpha != "off":
        from certgym.policy.alpha import optimise

        A, b = optimise(p, last, rows, A, b, config)
    if config.fold:
        iv = _spec_interval(p, rows)
        ilo, ihi = iv[:, :c], -iv[:, c:]
    else:  # C applied to the output's interval (before issue 17; kept for comparisons)
        olo, ohi = cur[0].reshape(B, -1), cur[1].reshape(B, -1)
        Cp, Cn = C.clamp(min=0), C.clamp(max=0)
        ilo = (Cp @ olo[..., None] + Cn @ ohi[..., None])[..., 0]
        ihi = (Cp @ ohi[..., None] + Cn @ olo[..., None])[..., 0]
        pad = gamma(n_out + 2) * (C.abs() @ _mag(olo, ohi)[..., None])[..., 0] + 1e-300
        ilo, ihi = ilo - pad, ihi + pad
    out = LinearBounds(A[:, :c], b[:, :c], -A[:, c:], -b[:, c:], box, ilo, ihi)
    if not keep:
        return out
    if not acts:
        empty = torch.zeros(B, 0, dtype=DTYPE, device=box.device)
        return out, (empty, empty)
    return out, tuple(torch.cat([p.pre[j][k].detach() for j in acts], 1) for k in (0, 1))
