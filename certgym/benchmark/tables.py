"""The benchmark app's collection: `collect` joins a sweep's job records into each
experiment's tables and figures (conf/experiment/), and `read_collect_dir` checks the sweep
directory `collect=` names."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np

from certgym.apps import AppError, load_reach
from certgym.apps.config import _plain
from certgym.benchmark.jobs import ENV_LABEL, PANEL_PAIR, _steps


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
