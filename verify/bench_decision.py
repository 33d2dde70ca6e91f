"""Where the policy bound's slack sits on small cells: the pixel grid against CROWN's relaxation.

    python verify/bench_decision.py [--cells 64]     # writes results/decision_slack.md

The main command's first step (`python verify/verify.py env=cartpole`: the shipped CartPole
25 px policy, the paper's box, the default verifier) gives 256 cells. On the first `--cells` of
them, taken as boxes, the logit difference (push right minus push left) is bounded with pixel
grids of 8 to 2048 cells per entity (`verify.cells`) and, on the default grid, with full
alpha-CROWN; each row gives the mean width of that bound, the share of cells on which both
actions stay possible, and the seconds. `sampled` is the real actor on `--samples` states of
each cell (corners first): the mean range of the difference, and the share of cells on which
its sign changes (those no bound can decide). All rows run in this process, on the same cells.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from bench_tightness import env_config  # the sibling script in verify/
from stable_baselines3 import PPO

from certgym.bounds import DTYPE, Box
from certgym.dynamics import get_system
from certgym.envs import make_env
from certgym.reach import ReachConfig, reach
from certgym.reach.cells import Cells
from certgym.reach.step import Deployed, Stepper
from certgym.utils import machine_info

GRIDS = (8, 32, 128, 512, 2048)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cells", type=int, default=64)
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--policy", default="results/policies/cartpole_25px.zip")
    parser.add_argument("--out", default="results")
    args = parser.parse_args(argv)
    if args.cells < 1 or args.samples < 16:
        parser.error(f"--cells must be >= 1 and --samples >= 16, got {args.cells}, {args.samples}")

    model = PPO.load(args.policy, device="cpu")
    env, system = make_env("cartpole", image_size=25), get_system("cartpole")
    box, _ = env_config("cartpole")  # the paper's box, as the main command uses
    first = reach(model, env.scene, 1, box, config=ReachConfig(n_samples=1, progress=False))
    boxes = torch.as_tensor(first.cell_boxes[1][: args.cells], dtype=DTYPE)
    B = boxes.shape[0]
    none = torch.zeros(B, 0, dtype=DTYPE)
    cells = Cells.boxes(boxes[..., 0], boxes[..., 1], none, none, torch.arange(B))

    # the real actor on sampled states of each cell (corners first)
    z = Box(boxes[..., 0], boxes[..., 1]).sample(args.samples, torch.Generator().manual_seed(0))
    obs = env.observe(z.reshape(-1, z.shape[-1]).numpy())
    with torch.no_grad():
        logits = Deployed(model, None).module(torch.as_tensor(obs)).double()
    d = (logits[:, 1] - logits[:, 0]).reshape(B, -1)
    sampled_width = float((d.amax(1) - d.amin(1)).mean())
    mixed = float(((d > 0).any(1) & (d < 0).any(1)).double().mean())

    stepper = Stepper(Deployed(model, None), env.scene, system, env, ReachConfig(progress=False))
    n = len(system.inputs)
    row = n + stepper.bounder.pairs.index((1, 0))  # the bound of logit 1 - logit 0

    def measure(**kw):
        t = time.perf_counter()
        dec = stepper.decide(cells, **kw)
        dt = time.perf_counter() - t
        width = float((dec.out[5][:, row] - dec.out[4][:, row]).mean())
        return width, float(dec.undecided.double().mean()), dt

    rows = []
    for g in GRIDS:
        w, u, dt = measure(grid=g)
        rows.append((f"CROWN, grid {g}" + (" (default)" if g == 32 else ""), w, u, dt))
        print(f"{rows[-1][0]}: width {w:.2f}, undecided {u:.2f}, {dt:.1f} s", flush=True)
    w, u, dt = measure(full_alpha=True)
    rows.append(("full alpha-CROWN, grid 32", w, u, dt))
    print(f"{rows[-1][0]}: width {w:.2f}, undecided {u:.2f}, {dt:.1f} s", flush=True)

    by = {r[0]: r for r in rows}
    base, g128 = by["CROWN, grid 32 (default)"], by["CROWN, grid 128"]
    finest, full = by[f"CROWN, grid {GRIDS[-1]}"], by["full alpha-CROWN, grid 32"]
    lines = [
        "# Where the policy bound's slack sits on small cells",
        "",
        f"The first {B} of the main command's 256 step-1 cells (CartPole 25 px, the shipped "
        "policy, the paper's",
        "box), taken as boxes. `width`: the mean width of the bound on logit 1 - logit 0; "
        "`undecided`: the share",
        "of cells on which both actions stay possible; seconds for all the cells, in this one run.",
        "",
        f"Machine: {machine_info()}",
        "",
        "| bound | width | undecided | s |",
        "|---|---|---|---|",
    ]
    lines += [f"| {name} | {w:.2f} | {u:.2f} | {dt:.1f} |" for name, w, u, dt in rows]
    lines += [
        f"| sampled ({args.samples} states per cell) | {sampled_width:.2f} | {mixed:.2f} "
        "(sign changes) | - |",
        "",
        "Both the pixel grid and CROWN's relaxation hold slack. In this run the finest grid",
        f"({GRIDS[-1]}) narrows the bound to {finest[1]:.2f} against full alpha-CROWN's "
        f"{full[1]:.2f}, and leaves",
        f"{finest[2]:.0%} of the cells undecided against {full[2]:.0%}, in "
        f"{finest[3] / full[3]:.0%} of its time; a grid of 128 takes",
        f"{(base[1] - g128[1]) / max(base[1] - finest[1], 1e-300):.0%} of the finest grid's "
        f"narrowing for {g128[3] / base[3]:.1f} times the default's",
        "cost. The default verifier therefore bounds each near-decided cell it leaves undecided",
        "once more on a grid of 128 (`verify.fine_cells`). What is left at the finest grid is",
        "the linear pixel bounds' own slack (they cannot follow the kinks of bilinear",
        "interpolation) and CROWN's relaxation of the network.",
        "",
        "Reproduce: `python verify/bench_decision.py`.",
    ]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "decision_slack.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'decision_slack.md'}")


if __name__ == "__main__":
    main()
