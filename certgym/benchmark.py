"""The benchmark app (`verify/benchmark.py`): one job per (env, image size, policy, verifier
setting), and the tables and figures joined from a sweep's job records.

Holds `run_job` (one job: `bench.kind=observation` times the observation bounds of the env's
initial box and draws the observation-set figure; `bench.kind=reach` runs the verify app's
whole verification and keeps its reach.json, reach.png and samples.npz), `check_bench` (the
torch-free checks of the `bench` section), `collect` (a sweep's records joined into the
experiment's tables and figures: `runtime`, `observation_sets`, `reach_sets`, `slackness`,
`image_sizes`, `sweep`; see conf/experiment/) and `PAPER_OBS_SECONDS` (the paper's Table).

Each job writes `job.json`, its record; `certgym.sweep.SweepSummary` calls `collect` at the
end of a multirun, and `python verify/benchmark.py collect=DIR` calls it on a finished sweep
(one that ran on SLURM, say).
"""

from __future__ import annotations

import json
import math
import shutil
import time
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from certgym.apps import (
    AppError,
    check_verify,
    env_parts,
    env_spec,
    load_reach,
    reach_config,
    verify,
    write_job_record,
)
from certgym.apps.config import _box_from, _int, _plain

KINDS = ("observation", "reach")
# The paper's Table (i9 CPU + RTX 4090): seconds per observation bound, by env and image size.
PAPER_OBS_SECONDS = {
    "pendulum": {10: 0.12, 25: 0.36, 50: 1.13, 100: 4.32},
    "cartpole": {10: 2.48, 25: 4.83, 50: 5.96, 100: 17.28},
    "acrobot": {10: 2.34, 25: 4.92, 50: 6.03, 100: 26.20},
}
# the pair of state variables each env's reach panels show
PANEL_PAIR = {
    "cartpole": ("x", "theta"),
    "pendulum": ("theta", "theta_dot"),
    "acrobot": ("theta1", "theta2"),
}
ENV_LABEL = {"cartpole": "CartPole", "pendulum": "Pendulum", "acrobot": "Acrobot"}


def check_bench(cfg: DictConfig) -> dict:
    """The `bench` section, checked (torch-free)."""
    b = cfg.get("bench")
    if b is None:
        raise AppError("the benchmark app needs a bench section (conf/benchmark_app.yaml)")
    if b.kind not in KINDS:
        raise AppError(f"bench.kind must be one of {KINDS}, got {b.kind!r}")
    return {
        "kind": b.kind,
        "experiment": b.get("experiment") or "adhoc",
        "repeat": _int(b.get("repeat", 3), "bench.repeat"),
        "width_samples": _int(b.get("width_samples", 500), "bench.width_samples"),
        "figure": bool(b.get("figure", True)),
        "untrained_fallback": bool(b.get("untrained_fallback", True)),
    }


def _setting(cfg) -> str:
    """The verifier setting's name: the `verify` config group option the job ran with."""
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        choice = HydraConfig.get().runtime.choices.get("verify")
        if choice:
            return str(choice)
    return str(cfg.verify.get("mode"))


# ---------------------------------------------------------------------------------- the jobs


def run_job(cfg: DictConfig, run_dir: Path) -> dict:
    """One benchmark job; writes `run_dir/job.json` (its record) and returns the record."""
    started = time.time()
    bench = check_bench(cfg)
    if bench["kind"] == "observation":
        rec = _observation_job(cfg, run_dir, bench)
    else:
        rec = _reach_job(cfg, run_dir, bench)
    import torch

    record = {
        "app": "benchmark",
        "status": "ok",
        "experiment": bench["experiment"],
        "kind": bench["kind"],
        **rec,
        "threads": torch.get_num_threads(),
        "started": started,
        "finished": time.time(),
    }
    write_job_record(run_dir, record)
    return record


def _observation_job(cfg, run_dir: Path, bench: dict) -> dict:
    from certgym.apps.config import _threads

    spec = env_spec(cfg)
    rcfg = reach_config(cfg.verify, "verify")
    if spec.state_names is not None:
        box = _box_from(cfg.env.initial_box, spec.state_names)
    _threads(cfg)
    import torch

    from certgym.bounds import Box
    from certgym.perception import observation_bounds
    from certgym.scene import render
    from certgym.utils import timed

    scene = env_parts(spec).scene
    if spec.state_names is None:
        box = _box_from(cfg.env.initial_box, scene.state_names)
    lo, hi = list(box[:, 0]), list(box[:, 1])
    for n in scene.nuisance_names:
        lo.append(scene.nuisance[n][0])
        hi.append(scene.nuisance[n][1])
    zbox = Box(lo, hi)
    mode, cells = rcfg.observation_mode, rcfg.cells

    def bound():
        return observation_bounds(scene, zbox, mode=mode, cells=cells)

    seconds = timed(bound, repeat=bench["repeat"])
    b = bound()
    z = zbox.sample(bench["width_samples"], generator=torch.Generator().manual_seed(0))
    widths = []
    for k in range(0, z.shape[1], 250):
        blo, bhi = b.evaluate(z[:, k : k + 250])
        widths.append(float((bhi - blo).mean()))
    ns = len(scene.state_names)
    img = render(scene, z[0, :, :ns], z[0, :, ns:] if scene.nuisance_names else None).image
    sampled = float((img.amax(0) - img.amin(0)).mean())
    if bench["figure"]:
        from certgym.plotting import observation_bounds_figure, save_figure

        label = ENV_LABEL.get(spec.name, spec.name)
        fig = observation_bounds_figure(
            b,
            zbox.centre[0],
            title=f"{label} at {scene.size} px: bounds at the box centre (mode {mode})",
        )
        save_figure(fig, run_dir / "observation_bounds.png")
    paper = PAPER_OBS_SECONDS.get(spec.name, {}).get(spec.image_size)
    return {
        "env": spec.name,
        "px": spec.image_size,
        "observation_mode": mode,
        "cells": cells,
        "seconds": seconds,
        "mean_width": float(np.mean(widths)),
        "sampled_range": sampled,
        "paper_seconds": paper,
        "speedup": (paper / seconds) if paper else None,
    }


def _stand_in(cfg, parts, path: Path) -> None:
    """An untrained PPO with the paper's six-layer actor (the env's activation): the stand-in
    where no policy is shipped (reported as `untrained`)."""
    from stable_baselines3 import PPO

    from certgym.policy.sb3 import policy_kwargs, ship_model

    kwargs = policy_kwargs("paper6", cfg.env.get("activation"), center=parts.env)
    ship_model(PPO("MlpPolicy", parts.env, seed=0, device="cpu", policy_kwargs=kwargs), path)


def _reach_job(cfg, run_dir: Path, bench: dict) -> dict:
    from certgym.apps.config import _threads

    job = check_verify(cfg, need_policy=not bench["untrained_fallback"])
    _threads(cfg)
    policy = "given"
    if job.policy is None:
        run_dir.mkdir(parents=True, exist_ok=True)
        path = run_dir / "untrained_policy.zip"
        _stand_in(cfg, env_parts(job.spec), path)
        job = job._replace(policy=path)
        policy = "untrained"
    elif job.policy.parent.name == "policies" and job.policy.parent.parent.name == "results":
        policy = "shipped"
    res = verify(cfg, run_dir, job=job)
    T = max(res.horizon_done, 1)
    t = res.timings_s
    b = np.asarray(res.boxes)
    angles = job.spec.angles or ()
    return {
        "env": job.spec.name,
        "px": job.spec.image_size,
        "setting": _setting(cfg),
        "mode": res.mode,
        "max_cells": job.reach.max_cells,
        "split_depth": job.reach.split_depth,
        "observation_mode": job.reach.observation_mode,
        "policy": policy,
        "T": res.horizon_done,
        "horizon": job.horizon,
        "stopped": res.stopped or None,  # why the run ended before its horizon (a time budget)
        "escapes": res.escapes,
        "n_samples": res.n_samples,
        "observation_s": t.get("observation", 0.0) / T,
        "policy_s": t.get("policy", 0.0) / T,
        "dynamics_s": t.get("dynamics", 0.0) / T,
        "step_s": t.get("total", 0.0) / T,
        "sampling_s": t.get("sampling", 0.0),
        "final_cells": (res.cells_per_step or [None])[-1],
        "slack_upper_T": res.slackness_upper[-1],
        "slack_lower_T": res.slackness_lower[-1],
        "properties": {p["variable"]: _verdict(p) for p in res.properties},
        "state_names": list(res.state_names),
        "angles": list(angles),
        "final_box": b[-1].tolist(),
        "slackness_upper": list(res.slackness_upper),
        "slackness_lower": list(res.slackness_lower),
        "cells_per_step": list(res.cells_per_step),
    }


def _verdict(p: dict) -> str:
    """A property record in a word: its status, where the box left it (`@k`) or, for a run
    a time budget stopped, the step it held to."""
    s = p["status"]
    if s == "unknown" and "lost_at" in p:
        return f"{s}@{p['lost_at']}"
    if "verified_until" in p:
        return f"{s} (in to step {p['verified_until']})"
    return s


def _steps(r) -> str:
    """The T column: the steps done, and the horizon when a time budget stopped the run."""
    if r.get("stopped"):
        return f"{r['T']} of {r.get('horizon', '?')} (stopped)"
    return str(r["T"])


# ---------------------------------------------------------------------------- the collection


def collect(sweep_dir, out=None, records=None) -> list[Path]:
    """Join the benchmark records of a sweep into the tables and figures of each experiment
    found in them; returns the files written (under `out`, default the sweep dir)."""
    from certgym.sweep import read_records

    sweep_dir = Path(sweep_dir)
    out = Path(out) if out else sweep_dir
    if not out.is_absolute():
        from certgym.apps.config import _abs

        out = _abs(str(out))
    records = read_records(sweep_dir) if records is None else records
    recs = [r for r in records if r.get("app") == "benchmark" and r.get("status") == "ok"]
    if not recs:
        return []
    out.mkdir(parents=True, exist_ok=True)
    groups: dict[str, list] = {}
    for r in recs:
        groups.setdefault(r.get("experiment", "adhoc"), []).append(r)
    written: list[Path] = []
    for exp, rs in groups.items():
        makers = MAKERS.get(exp) or (
            [_runtime] if all(r["kind"] == "observation" for r in rs) else [_reach_table]
        )
        for maker in makers:
            written += maker(exp, rs, sweep_dir, out)
    return written


def _machine() -> str:
    from certgym.utils import machine_info

    return machine_info()


def _header(title: str, exp: str, rs: list, extra: list[str]) -> list[str]:
    import os

    threads = sorted({r.get("threads") for r in rs if r.get("threads")})
    loads = [r["load"] for r in rs if isinstance(r.get("load"), (int, float))]
    cores = os.cpu_count() or 1
    load = (
        f" The 1-minute load average when the jobs ended was at most {max(loads):.1f} on "
        f"{cores} cores"
        + (
            " (above the core count: other work competed, so timings are indicative)."
            if max(loads) > cores
            else "."
        )
        if loads
        else ""
    )
    made = (
        f"`python verify/benchmark.py -m experiment={exp}` ({len(rs)} jobs; conf/"
        f"experiment/{exp}.yaml)"
        if exp in MAKERS
        else f"a multirun of `python verify/benchmark.py` ({len(rs)} jobs, no experiment: "
        "each job's overrides are in the sweep's summary.md)"
    )
    return [
        f"# {title}",
        "",
        f"Made by {made}. Machine: {_machine()}; torch threads per job: {threads}." + load,
        "",
        *extra,
    ]


def _write(out: Path, name: str, lines: list[str], rs: list) -> list[Path]:
    md, js = out / f"{name}.md", out / f"{name}.json"
    md.write_text("\n".join(lines) + "\n")
    keep = [{k: v for k, v in r.items() if k not in ("overrides",)} for r in rs]
    js.write_text(json.dumps(keep, indent=2, default=str) + "\n")
    return [md, js]


def _envs(rs) -> list[str]:
    order = ["pendulum", "cartpole", "acrobot"]  # the paper's order
    return sorted({r["env"] for r in rs}, key=lambda e: (order.index(e) if e in order else 99, e))


def _settings(rs) -> list[str]:
    order = ["paper", "tight", "split", "default"]
    return sorted(
        {r.get("setting", "?") for r in rs}, key=lambda s: (order.index(s) if s in order else 99, s)
    )


def _runtime(exp, rs, sweep_dir, out) -> list[Path]:
    rs = [r for r in rs if r["kind"] == "observation"]
    if not rs:
        return []
    envs = _envs(rs)
    sizes = sorted({r["px"] for r in rs})
    modes = sorted({r["observation_mode"] for r in rs}, key=lambda m: (m != "state", m))
    by = {(r["env"], r["px"], r["observation_mode"]): r for r in rs}
    lines = _header(
        "Observation bounds: seconds per bound beside the paper's Table",
        exp,
        rs,
        [
            "One observation bound (every entity's pixel-wise linear bounds, blended) over each",
            "env's initial box (conf/env/*.yaml: the paper's boxes, velocities fixed), best of",
            "`bench.repeat` runs after a warm-up. The paper's figures (its Table; i9 CPU + RTX",
            "4090) are beside; `paper` mode is the paper's route (bounds in the transformation",
            "parameters, then composed), `state` certgym's default (bounds in the state).",
            "The same bounds timed on a quiet machine: results/observation_runtime.md",
            "(verify/bench_observation.py).",
            "",
            "## Seconds: certgym (`state`) / the paper's Table (speed-up)",
            "",
            "| env | " + " | ".join(f"{s} px" for s in sizes) + " |",
            "|---|" + "---|" * len(sizes),
        ],
    )
    main = "state" if "state" in modes else modes[0]
    for e in envs:
        cells = []
        for s in sizes:
            r = by.get((e, s, main))
            if r is None:
                cells.append("")
            elif r.get("paper_seconds"):
                cells.append(
                    f"{r['seconds']:.4f} / {r['paper_seconds']:.2f} "
                    f"({r['paper_seconds'] / r['seconds']:.0f}x)"
                )
            else:
                cells.append(f"{r['seconds']:.4f}")
        lines.append(f"| {ENV_LABEL.get(e, e)} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Every mode: seconds / mean width (same run)",
        "",
        "Mean width: mean over pixels and RGB of upper - lower at sampled states of the box;",
        "sampled range: mean over pixels of max - min of the true render over those states.",
        "",
        "| env | px | " + " | ".join(f"{m}: s / width" for m in modes) + " | sampled range |",
        "|---|---|" + "---|" * len(modes) + "---|",
    ]
    for e in envs:
        for s in sizes:
            row = [by.get((e, s, m)) for m in modes]
            if not any(row):
                continue
            cells = [f"{r['seconds']:.4f} / {r['mean_width']:.5f}" if r else "" for r in row]
            rng = next(r for r in row if r)["sampled_range"]
            lines.append(
                f"| {ENV_LABEL.get(e, e)} | {s} | " + " | ".join(cells) + f" | {rng:.5f} |"
            )
    return _write(out, exp, lines, rs)


def _observation_sets(exp, rs, sweep_dir, out) -> list[Path]:
    import matplotlib.pyplot as plt

    rs = [r for r in rs if r["kind"] == "observation"]
    written = []
    images = []
    for e in _envs(rs):
        for r in sorted((r for r in rs if r["env"] == e), key=lambda r: r["px"]):
            src = sweep_dir / r["dir"] / "observation_bounds.png"
            if not src.exists():
                continue
            dst = out / f"observation_bounds_{e}_{r['px']}px_{r['observation_mode']}.png"
            shutil.copyfile(src, dst)
            written.append(dst)
            images.append(plt.imread(dst))
    if images:
        fig, axes = plt.subplots(len(images), 1, figsize=(12, 4.6 * len(images)), squeeze=False)
        for ax, img in zip(axes[:, 0], images, strict=True):
            ax.imshow(img)
            ax.axis("off")
        fig.tight_layout()
        dst = out / f"{exp}.png"
        fig.savefig(dst, dpi=110)
        plt.close(fig)
        written.append(dst)
    return written + _runtime(exp, rs, sweep_dir, out)


def _fmt_width(r) -> str:
    b = np.asarray(r["final_box"])
    parts = []
    for k, n in enumerate(r["state_names"]):
        w = float(b[k, 1] - b[k, 0])
        parts.append(f"{n} {math.degrees(w):.3g}°" if n in r.get("angles", []) else f"{n} {w:.3g}")
    return ", ".join(parts)


def _reach_table(exp, rs, sweep_dir, out, title=None, extra=None) -> list[Path]:
    rs = [r for r in rs if r["kind"] == "reach"]
    if not rs:
        return []
    lines = _header(
        title or "Closed-loop reachability",
        exp,
        rs,
        (extra or [])
        + [
            "Settings (conf/verify/): `paper` is the paper's algorithm (one box, actions",
            "concretised to an interval, pixel bounds in the transformation parameters);",
            "`tight` one box with actions kept linear in the state and pixel bounds in the state;",
            "`split` certgym's cells (symbolic, undecided cells split, merged to a budget).",
            "`escapes` counts sampled closed-loop trajectories (the real renderer, SB3 policy and",
            "Gymnasium step) leaving the reachable sets; it must be 0. Widths are of the final",
            "union box (angles in degrees). `untrained`: no policy is shipped at that size, so",
            "an untrained actor of the same architecture stands in. `T`: the steps verified",
            "(`k of T (stopped)`: a time budget, `verify.budget_s`, ended the run early).",
            "",
            "| env | px | setting | policy | T | final widths | properties | slack+ at T | "
            "slack- at T | cells at T | s/step | obs s | policy s | dyn s | escapes |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ],
    )
    settings = _settings(rs)
    for r in sorted(
        rs,
        key=lambda r: (_envs(rs).index(r["env"]), r["px"], settings.index(r.get("setting", "?"))),
    ):
        props = ", ".join(f"{k}: {v}" for k, v in r.get("properties", {}).items())
        lines.append(
            f"| {ENV_LABEL.get(r['env'], r['env'])} | {r['px']} | {r.get('setting')} | "
            f"{r.get('policy')} | {_steps(r)} | {_fmt_width(r)} | {props} | "
            f"{r['slack_upper_T']:.4g} | {r['slack_lower_T']:.4g} | {r.get('final_cells')} | "
            f"{r['step_s']:.3f} | {r['observation_s']:.3f} | {r['policy_s']:.3f} | "
            f"{r['dynamics_s']:.3f} | {r['escapes']} / {r['n_samples']} |"
        )
    return _write(out, exp, lines, rs)


def _load(sweep_dir, r):
    try:
        return load_reach(sweep_dir / r["dir"])
    except (OSError, KeyError, ValueError):
        return None


def _reach_sets(exp, rs, sweep_dir, out) -> list[Path]:
    from certgym.plotting import reach_grid_figure, save_figure

    rs = [r for r in rs if r["kind"] == "reach"]
    envs, settings = _envs(rs), _settings(rs)
    sizes = sorted({r["px"] for r in rs})

    def col_of(e, px):  # a column per env, or per env and size when the sweep has several
        label = ENV_LABEL.get(e, e)
        return label if len(sizes) == 1 else f"{label}, {px} px"

    panels = {(r.get("setting"), col_of(r["env"], r["px"])): _load(sweep_dir, r) for r in rs}
    ran = {(r["env"], r["px"]) for r in rs}
    cols = [col_of(e, px) for e in envs for px in sizes if (e, px) in ran]
    inv = {col_of(e, px): e for e in envs for px in sizes}

    def pair(col):
        e = inv[col]
        r = next(r for r in rs if r["env"] == e)
        return PANEL_PAIR.get(e, tuple(r["state_names"][:2]))

    fig = reach_grid_figure(
        {k: v for k, v in panels.items() if v is not None},
        settings,
        cols,
        pair,
        title=f"Reachable sets at {'/'.join(map(str, sizes))} px: rows are verifier settings "
        "(paper = the paper's algorithm), boxes per step over sampled trajectories",
        cells=True,
    )
    dst = out / f"{exp}.png"
    save_figure(fig, dst)
    for r in rs:  # each run's own full figure
        src = sweep_dir / r["dir"] / "reach.png"
        if src.exists():
            shutil.copyfile(src, out / f"{exp}_{r['env']}_{r['px']}px_{r.get('setting')}.png")
    return [dst] + _reach_table(exp, rs, sweep_dir, out, "The reachable-set figure's runs")


def _image_sizes(exp, rs, sweep_dir, out) -> list[Path]:
    from certgym.plotting import reach_grid_figure, save_figure

    rs = [r for r in rs if r["kind"] == "reach"]
    written = []
    for e in _envs(rs):
        er = [r for r in rs if r["env"] == e]
        sizes = sorted({r["px"] for r in er})
        cols = [f"{s} px" for s in sizes]
        panels = {(r.get("setting"), f"{r['px']} px"): _load(sweep_dir, r) for r in er}
        fig = reach_grid_figure(
            {k: v for k, v in panels.items() if v is not None},
            _settings(er),
            cols,
            lambda col, e=e, er=er: PANEL_PAIR.get(e, tuple(er[0]["state_names"][:2])),
            title=f"{ENV_LABEL.get(e, e)}: reachable sets from one initial box at "
            f"{', '.join(cols)} (one policy per size)",
            cells=True,
        )
        dst = out / f"{exp}_{e}.png"
        save_figure(fig, dst)
        written.append(dst)
    return written + _reach_table(exp, rs, sweep_dir, out, "Reachable sets by image size")


def _slackness(exp, rs, sweep_dir, out) -> list[Path]:
    from certgym.plotting import save_figure, slackness_figure

    rs = [r for r in rs if r["kind"] == "reach"]
    from types import SimpleNamespace

    series: dict = {}
    for e in _envs(rs):
        g = series.setdefault(ENV_LABEL.get(e, e), {})
        for r in sorted(
            (r for r in rs if r["env"] == e),
            key=lambda r: (r["px"], _settings(rs).index(r.get("setting", "?"))),
        ):
            label = f"{r['px']} px, {r.get('setting')}" + (
                " (untrained)" if r.get("policy") == "untrained" else ""
            )
            g[label] = SimpleNamespace(
                slackness_upper=r["slackness_upper"], slackness_lower=r["slackness_lower"]
            )
    fig = slackness_figure(
        series,
        title="Slackness (Eq. slack) against the horizon, per image "
        "resolution and verifier setting",
    )
    dst = out / f"{exp}.png"
    save_figure(fig, dst)
    return [dst] + _reach_table(exp, rs, sweep_dir, out, "Slackness by image resolution")


MAKERS = {
    "runtime": [_runtime],
    "observation_sets": [_observation_sets],
    "reach_sets": [_reach_sets],
    "slackness": [_slackness],
    "image_sizes": [_image_sizes],
    "sweep": [_reach_table],
}


def read_collect_dir(path) -> Path:
    """The sweep directory `collect=` names, checked."""
    p = Path(_plain(path))
    if not p.is_dir():
        raise AppError(f"collect: no such sweep directory {p}")
    return p
