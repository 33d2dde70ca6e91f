"""Tightness of the reach sets: what each way of representing them proves, in one run.

    python verify/bench_tightness.py            # writes results/tightness.{md,json} and figures

For each environment at 25, 50 and 100 px (the shipped policy, or an untrained one of the same
architecture where none is shipped, marked so), T = 10 (and T = 20 for CartPole), from the
env's default initial box (conf/env/*.yaml, the paper's boxes) with its properties, these
verifier settings run on the same policy:

- `single`: today's single-box `tight` reach (one box per step, the union over actions);
- `partition64`: the initial box cut into 64 cells (each propagated as a box, no splitting);
- `split K=64/256/1024`: boxes, with per-step splitting of undecided cells and a cell budget K;
- `symbolic K=256`: splitting up to 12 cuts deep, cells linear in their initial states;
- `symbolic K=256 fine`: the same, with a last try on a pixel grid of 128 cells for the cells
  left undecided near deciding (the verifier's default until 6859580);
- `tight K=256 fine`: the same with box cells (the verifier's default,
  conf/verify/default.yaml);
- `split K=512 unbudgeted`: boxes with K = 512 (conf/verify/thorough.yaml), only for Acrobot
  at 25 px, whose goal sets no time limit, and without the budget;
- `tight K=384 fine`: the verifier's default with K = 384 (`verify.max_cells=384`), only for
  CartPole at 25 and 50 px and T = 10, within the budget;
- `tight K=512 fine unbudgeted`: the verifier's default with K = 512 (`verify.max_cells=512`),
  only for CartPole at 25 and 50 px and T = 10, without the budget: how far more cells go on
  the goals when time is not counted.

Each run's verification time is capped by `--budget` seconds (the run then reports the steps it
completed). For each: the final step's width ratio per variable (box width over the sampled
range), the slackness per step (in the .json), each property's verdict and the first step at
which its box left it, the seconds of verification (sampling excluded), and the escapes over
`--samples` trajectories of the real closed loop (the wrapper's renderer, the SB3 policy,
Gymnasium's step), sampled once per (env, size, T) and checked against every run's cells.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_reach import untrained_policy  # the sibling script in verify/
from omegaconf import OmegaConf
from stable_baselines3 import PPO

from certgym.dynamics import get_system
from certgym.envs import make_env
from certgym.reach import ReachConfig, reach
from certgym.reach.check import escapes, initial_samples, simulate, slackness
from certgym.reach.step import Deployed
from certgym.utils import machine_info

CONF = Path(__file__).resolve().parents[1] / "conf"
SIZES = (25, 50, 100)
ENVS = ("cartpole", "pendulum", "acrobot")
# `cells` (the pixel-bound grid per entity, default 32) and `fine_cells` (the finer grid's
# last try, default 128) pinned, so that a change of a default does not silently change what a
# row measures
_COARSE = dict(cells=32, fine_cells=0)
SETTINGS = {
    "single": dict(mode="tight", max_cells=1, split_depth=0, **_COARSE),
    "partition64": dict(mode="tight", partitions=64, max_cells=64, split_depth=0, **_COARSE),
    "split K=64": dict(mode="tight", max_cells=64, split_depth=8, **_COARSE),
    "split K=256": dict(mode="tight", max_cells=256, split_depth=8, **_COARSE),
    "split K=1024": dict(mode="tight", max_cells=1024, split_depth=8, **_COARSE),
    "symbolic K=256": dict(mode="symbolic", max_cells=256, split_depth=12, **_COARSE),
    "symbolic K=256 fine": dict(  # the default until 6859580
        mode="symbolic", max_cells=256, split_depth=12, cells=32, fine_cells=128
    ),
    "tight K=256 fine": dict(  # the default (conf/verify/default.yaml)
        mode="tight", max_cells=256, split_depth=12, cells=32, fine_cells=128
    ),
    # conf/verify/thorough.yaml, for the one goal that sets no time limit: run only there,
    # without the budget
    "split K=512 unbudgeted": dict(
        mode="tight", max_cells=512, split_depth=8, cut_order="score", **_COARSE
    ),
    "tight K=384 fine": dict(  # the default with verify.max_cells=384
        mode="tight", max_cells=384, split_depth=12, cells=32, fine_cells=128
    ),
    "tight K=512 fine unbudgeted": dict(  # the default with verify.max_cells=512
        mode="tight", max_cells=512, split_depth=12, cells=32, fine_cells=128
    ),
}
# settings that run only for these (env, size, horizon)s (those named `unbudgeted` without
# --budget)
ONLY = {
    "split K=512 unbudgeted": {("acrobot", 25, 10)},
    "tight K=384 fine": {("cartpole", 25, 10), ("cartpole", 50, 10)},
    "tight K=512 fine unbudgeted": {("cartpole", 25, 10), ("cartpole", 50, 10)},
}
GOALS = """\
Goals (issue 11), from the paper's boxes on this 2-core CPU:
- CartPole 25 and 50 px: |theta| <= 12 deg and |x| <= 2.4 verified for T = 10 in at most
  60 s of verification, width ratio at T = 10 at most 3 for x and theta;
- Acrobot 25 px: no box vacuous for T = 10 (theta1 and theta2 widths below pi), and
  |theta1| <= 90 deg verified for T = 10;
- Pendulum 25 px: width ratio at T = 10 at most 1.5 for both variables."""


def _code_version() -> str:
    """This checkout's commit, with `+changes` when the tree (results/ aside) differs from it."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    head = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True
    ).stdout.strip()
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=no", "--", ".", ":!results"],
        cwd=root,
        capture_output=True,
        text=True,
    ).stdout.strip()
    return (head or "unknown") + ("+changes" if dirty else "")


def env_config(name: str):
    c = OmegaConf.to_container(OmegaConf.load(CONF / "env" / f"{name}.yaml"), resolve=True)
    return c["initial_box"], c.get("properties") or {}


def one_run(model, scene, env, system, horizon, box, props, setting, budget, samples, x0):
    # reach's own 2000 samples (the verifier's default) guide its cuts (cut_order="samples");
    # the shared samples are checked below
    cfg = ReachConfig(progress=False, budget_s=budget, **SETTINGS[setting])
    t0 = time.perf_counter()
    r = reach(model, scene, horizon, box, config=cfg, properties=props, system=system, env=env)
    wall = time.perf_counter() - t0
    h = r.horizon_done
    wrapped = system.wrapped_index
    s = samples[: h + 1]
    esc = int(escapes(r.cell_boxes, s, wrapped).sum())
    up, lo, ratio = slackness(r.boxes, s, wrapped)
    from certgym.reach.check import properties

    verdicts = properties(props, r.state_names, r.boxes, s, x0, horizon)
    t = r.timings_s
    return {
        "setting": setting,
        "horizon": horizon,
        "horizon_done": h,
        "seconds": t["total"],
        "seconds_wall": wall,
        "stages_s": {k: t[k] for k in ("observation", "policy", "dynamics", "envelope")},
        "escapes": esc,
        "n_samples": int(s.shape[1]),
        "width_ratio": ratio[-1],
        "widths": (r.boxes[-1, :, 1] - r.boxes[-1, :, 0]).tolist(),
        "max_angle_width": [float((r.boxes[:, k, 1] - r.boxes[:, k, 0]).max()) for k in wrapped],
        "slackness_upper": up,
        "slackness_lower": lo,
        "properties": verdicts,
        "cells_per_step": r.cells_per_step,
        "merges": r.merges,
        "splits": r.splits,
        "stopped": r.stopped,
        "boxes": r.boxes.tolist(),
    }


def figure(rows, names, out: Path):
    """Per env at its smallest size: the width of each variable per step, every setting,
    beside the sampled range."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for env in sorted({r["env"] for r in rows}):
        rs = [
            r
            for r in rows
            if r["env"] == env
            and r["size"] == min(x["size"] for x in rows if x["env"] == env)
            and r["horizon"] == 10
        ]
        if not rs:
            continue
        n = len(names[env])
        fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.6), squeeze=False)
        for k, ax in enumerate(axes[0]):
            for r in rs:
                b = np.asarray(r["boxes"])
                ax.semilogy(
                    range(b.shape[0]),
                    np.maximum(b[:, k, 1] - b[:, k, 0], 1e-9),
                    "o-",
                    ms=3,
                    label=r["setting"],
                )
            sr = np.asarray(rs[0]["sampled_range"])[:, k]  # (T + 1, n_x): per step
            ax.semilogy(range(len(sr)), np.maximum(sr, 1e-9), "k--", label="sampled range")
            ax.set_title(names[env][k])
            ax.set_xlabel("step")
            ax.grid(alpha=0.3)
        axes[0, 0].set_ylabel("box width")
        axes[0, -1].legend(fontsize=7)
        fig.suptitle(f"{env} at {rs[0]['size']} px: reach-box widths per setting")
        fig.tight_layout()
        fig.savefig(out / f"tightness_{env}.png", dpi=100)
        plt.close(fig)


# where the rows without a `machine` field were measured (the sessions before c4bd4a3)
_XEON = "Intel(R) Xeon(R) Processor; 2 cores, torch 2.13.0+cpu with 2 threads; Python 3.11.7"


def _machines(rows) -> dict:
    """{machine: the codes of its rows}, in the order of the rows."""
    out: dict = {}
    for r in rows:
        codes = out.setdefault(r.get("machine", _XEON), [])
        if r.get("code", "up to 88d892b") not in codes:
            codes.append(r.get("code", "up to 88d892b"))
    return out


def _met(rs) -> str:
    return f"MET ({rs[0]['setting']})" if rs else "NOT met"


def goals(rows) -> list[str]:
    """Each goal: met or not, with the best figure reached and the setting that reached it."""

    def pick(env, size, horizon=10):
        return [
            r for r in rows if r["env"] == env and r["size"] == size and r["horizon"] == horizon
        ]

    def status(r, var):
        return next(p["status"] for p in r["properties"] if p["variable"] == var)

    def ratio(r, k):
        v = r["width_ratio"][k]
        return math.inf if v is None else v

    out = []
    for size in (25, 50):
        rs = pick("cartpole", size)
        if not rs:
            continue
        ok = [
            r
            for r in rs
            if r["horizon_done"] == 10
            and status(r, "theta") == "verified"
            and status(r, "x") == "verified"
            and r["seconds"] <= 60
        ]
        tight = [r for r in ok if ratio(r, 0) <= 3 and ratio(r, 2) <= 3]
        untimed = [
            r
            for r in rs
            if r["horizon_done"] == 10
            and status(r, "theta") == "verified"
            and status(r, "x") == "verified"
            and ratio(r, 0) <= 3
            and ratio(r, 2) <= 3
        ]
        full = [r for r in rs if r["horizon_done"] == 10] or rs
        best = min(full, key=lambda r: ratio(r, 2))
        out.append(
            f"- CartPole {size} px: both properties verified in <= 60 s: {_met(ok)}; with width "
            f"ratio <= 3 for x and theta: {_met(tight)} (without the 60 s: {_met(untimed)}"
            + (f", {untimed[0]['seconds']:.0f} s" if untimed else "")
            + "). Best theta ratio at step "
            f"{best['horizon_done']}: {ratio(best, 2):.3g} ({best['setting']}: theta "
            f"{status(best, 'theta')}, {best['seconds']:.0f} s); "
            f"{sum(r['horizon_done'] < 10 for r in rs)} of {len(rs)} settings stopped at the "
            "budget before step 10."
        )
    rs = pick("acrobot", 25)
    if rs:
        finite = [r for r in rs if r["horizon_done"] == 10 and max(r["max_angle_width"]) < math.pi]
        both = [r for r in finite if status(r, "theta1") == "verified"]
        full = [r for r in rs if r["horizon_done"] == 10] or rs
        best = min(full, key=lambda r: max(r["max_angle_width"]))
        out.append(
            f"- Acrobot 25 px: no vacuous box: {_met(finite)}; with |theta1| <= 90 deg verified: "
            f"{_met(both)}. Smallest largest angle width {max(best['max_angle_width']):.3g} rad "
            f"({best['setting']}, {best['horizon_done']} steps done)."
        )
    rs = pick("pendulum", 25)
    if rs:
        ok = [r for r in rs if r["horizon_done"] == 10 and max(ratio(r, 0), ratio(r, 1)) <= 1.5]
        best = min(rs, key=lambda r: max(ratio(r, 0), ratio(r, 1)))
        out.append(
            f"- Pendulum 25 px: width ratio <= 1.5: {_met(ok)}. Best "
            f"{max(ratio(best, 0), ratio(best, 1)):.3g} ({best['setting']})."
        )
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--envs", nargs="*", default=list(ENVS))
    parser.add_argument("--sizes", nargs="*", type=int, default=list(SIZES))
    parser.add_argument("--settings", nargs="*", default=list(SETTINGS))
    parser.add_argument("--samples", type=int, default=10_000)
    parser.add_argument("--budget", type=float, default=60.0, help="seconds per run")
    parser.add_argument("--policies", default="results/policies")
    parser.add_argument("--out", default="results")
    parser.add_argument(
        "--resume", action="store_true", help="keep the runs already in OUT/tightness.json"
    )
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, names = [], {}
    if args.resume and (out / "tightness.json").exists():
        rows = json.loads((out / "tightness.json").read_text())
    done = {(r["env"], r["size"], r["horizon"], r["setting"]) for r in rows}
    code = _code_version()
    tmp = tempfile.TemporaryDirectory()
    for name in args.envs:
        box, props = env_config(name)
        system = get_system(name)
        names[name] = system.state_names
        for size in args.sizes:
            path = Path(args.policies) / f"{name}_{size}px.zip"
            trained = path.exists()
            if not trained:
                path = Path(tmp.name) / f"untrained_{name}_{size}px.zip"
                untrained_policy(name, size, path)
            model = PPO.load(path, device="cpu")
            env = make_env(name, image_size=size)
            for horizon in (10, 20) if name == "cartpole" else (10,):
                todo = [
                    st
                    for st in args.settings
                    if (name, size, horizon, st) not in done
                    and (st not in ONLY or (name, size, horizon) in ONLY[st])
                ]
                if not todo:
                    continue
                ib = np.array([box[n] for n in system.state_names], dtype=np.float64)
                rng = np.random.default_rng(0)
                x0 = initial_samples(ib[:, 0], ib[:, 1], args.samples, rng)
                t0 = time.perf_counter()
                samples = simulate(Deployed(model, None), system, env, x0, horizon, rng)
                t_samples = time.perf_counter() - t0
                spread = [
                    (samples[t].max(0) - samples[t].min(0)).tolist() for t in range(horizon + 1)
                ]
                for setting in todo:
                    rec = one_run(
                        model,
                        env.scene,
                        env,
                        system,
                        horizon,
                        box,
                        props,
                        setting,
                        None if setting.endswith("unbudgeted") else args.budget,
                        samples,
                        x0,
                    )
                    rec.update(
                        env=name,
                        size=size,
                        code=code,
                        machine=machine_info(),
                        policy="shipped" if trained else "untrained",
                        sampling_s=t_samples,
                        sampled_range=spread,
                    )
                    rows.append(rec)
                    verdict = ", ".join(
                        f"{p['variable']} {p['status']}"
                        + (f"@{p['lost_at']}" if "lost_at" in p else "")
                        for p in rec["properties"]
                    )
                    ratio = ", ".join("-" if v is None else f"{v:.3g}" for v in rec["width_ratio"])
                    print(
                        f"{name} {size}px T={horizon} {setting:15s} {rec['seconds']:7.1f}s "
                        f"steps {rec['horizon_done']} escapes {rec['escapes']} ratio [{ratio}] "
                        f"{verdict}",
                        flush=True,
                    )
                    (out / "tightness.json").write_text(json.dumps(rows, indent=1) + "\n")
    for env in {r["env"] for r in rows} - set(names):  # kept from an earlier run (--resume)
        names[env] = get_system(env).state_names
    figure(rows, names, out)
    lines = [
        "# Tightness of the reach sets",
        "",
        "What each representation of the reach sets proves, from the env's default initial box",
        "(the paper's) with the env's properties, on the same policy in one run. `ratio` is the",
        "final step's box width over the range of the sampled states, per variable (`-`: the",
        "samples do not spread); verdicts give the first step at which a box left the property",
        "(`@k`); `s` is verification time (sampling excluded), capped at "
        f"{args.budget:.0f} s per run (then `steps` < T; `unbudgeted`: not capped); escapes "
        f"count the {args.samples}",
        "sampled trajectories of the real closed loop that leave every cell of some step. The",
        "slackness per step is in tightness.json. `code`: the commit each run was measured on",
        "(`+changes`: with uncommitted changes on top).",
        "",
        "Machine, per row (`machine` in tightness.json; the rows before c4bd4a3 do not say, and"
        f" ran on {_XEON}):",
        *(
            f"- {m}" + ("" if m == _XEON else f": the rows of code {', '.join(c)}")
            for m, c in _machines(rows).items()
        ),
        "",
        "| env | px | policy | T | setting | code | s | steps | escapes | "
        "width ratio (final step) | properties | cells (final) | merges |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ratio = ", ".join(
            f"{n} {'-' if v is None else f'{v:.3g}'}"
            for n, v in zip(names[r["env"]], r["width_ratio"], strict=True)
        )
        verdict = "; ".join(
            f"{p['variable']} {p['status']}" + (f" @{p['lost_at']}" if "lost_at" in p else "")
            for p in r["properties"]
        )
        lines.append(
            f"| {r['env']} | {r['size']} | {r['policy']} | {r['horizon']} | {r['setting']} | "
            f"{r.get('code', 'up to 88d892b')} | {r['seconds']:.1f} | {r['horizon_done']} | "
            f"{r['escapes']} / {r['n_samples']} | "
            f"{ratio} | {verdict} | {r['cells_per_step'][-1]} | {sum(r['merges'])} |"
        )
    lines += ["", GOALS, "", "This run:", *goals(rows), ""]
    lines += [
        "Figures: `tightness_<env>.png` (box width per step and setting, at the smallest size).",
        "",
        f"Reproduce: `python verify/bench_tightness.py --budget {args.budget:g}` ({len(rows)} "
        "runs; `--resume` keeps the runs already in tightness.json and rebuilds this file).",
    ]
    (out / "tightness.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'tightness.md'}")


if __name__ == "__main__":
    main()
