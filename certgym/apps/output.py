"""What the apps write for a person and for a sweep: `summary` (the text of a verification,
angles in degrees, each verdict explained), the log and atomic-write helpers, each job's record
(job.json) and `run_app` (a Hydra task function's error handling and record)."""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import time
import traceback
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from certgym.apps.config import (
    AppError,
)
from certgym.utils import guess_angles

log = logging.getLogger("certgym.apps")

# ------------------------------------------------------------------------------- the summary


def _deg(v: float) -> str:
    return f"{math.degrees(v):+.2f}°" if math.isfinite(v) else ("+inf" if v > 0 else "-inf")


def _interval(lo: float, hi: float, angle: bool) -> str:
    rad = f"[{lo:+.4f}, {hi:+.4f}]"
    return f"{rad} = [{_deg(lo)}, {_deg(hi)}]" if angle else rad


def _prop_bounds(name: str, lo: float, hi: float, angle: bool) -> str:
    if angle:
        return f"{name} in [{_deg(lo)}, {_deg(hi)}] (= [{lo:.4f}, {hi:.4f}] rad)"
    return f"{name} in [{lo:g}, {hi:g}]"


def explain_property(p: dict, result, angle: bool) -> str:
    """One property's verdict, with what it means."""
    k = list(result.state_names).index(p["variable"])
    lo, hi = p["bounds"]
    head = _prop_bounds(p["variable"], lo, hi, angle)
    T = int(np.asarray(result.boxes).shape[0]) - 1
    status = p["status"]
    if status == "verified":
        return f"{head}: verified: the reachable box of every step 0..{T} lies inside it"
    if status == "violated":
        c = p["counterexample"]
        v = c["value"]
        val = f"{v:+.4f} rad ({_deg(v)})" if angle else f"{v:+.4g}"
        x0 = ", ".join(f"{x:.4g}" for x in c["initial_state"])
        return (
            f"{head}: violated: a sampled closed-loop trajectory from x0 = [{x0}] reaches "
            f"{p['variable']} = {val} at step {c['step']} (a real counterexample)"
        )
    t = p.get("lost_at")
    if t is None:  # every box so far lies inside: the sets are unsound, or the run was cut
        done = p.get("verified_until", T)
        inside = f"{head}: unknown: the reachable box of every step 0..{done} lies inside it"
        if p.get("unsound"):
            return (
                f"{inside}, but {p['unsound']} sampled trajectories leave the reachable sets, "
                "so they are not sound and verify nothing"
            )
        return (
            f"{inside}, but the run stopped before its horizon (the time budget: more "
            "verify.budget_s, or none, may decide it)"
        )
    box = np.asarray(result.boxes)[t, k]
    where = f" ({_interval(box[0], box[1], angle)})"
    return (
        f"{head}: unknown: the reachable box left it at step {t}{where}, and none of the "
        f"{result.n_samples} sampled trajectories did; the bound may be loose (try more "
        "verify.max_cells, verify.split_depth, verify.split_evals or verify.partitions) or the "
        "property may fail from states the samples missed"
    )


def summary(result, angles=None) -> str:
    """The text a person reads: the box of every step (angles also in degrees), the
    slackness, the soundness check, each property's verdict explained, and the timings."""
    names = list(result.state_names)
    angles = set(guess_angles(names) if angles is None else angles)
    boxes = np.asarray(result.boxes)
    cells = list(getattr(result, "cells_per_step", []) or [])
    width = {n: 24 + (20 if n in angles else 0) for n in names}
    head = (
        "step | "
        + " | ".join(f"{(n + (' (rad = deg)' if n in angles else '')):^{width[n]}s}" for n in names)
        + " | slack+   slack- | cells"
    )
    lines = [head, "-" * len(head)]
    for t in range(boxes.shape[0]):
        row = " | ".join(
            f"{_interval(b[0], b[1], n in angles):^{width[n]}s}"
            for n, b in zip(names, boxes[t], strict=True)
        )
        k = cells[t] if t < len(cells) else ""
        lines.append(
            f"{t:4d} | {row} | {result.slackness_upper[t]:7.4f}  "
            f"{result.slackness_lower[t]:7.4f} | {k}"
        )
    lines.append("")
    if getattr(result, "stopped", ""):
        lines.append(f"stopped early: {result.stopped}")
    lines.append(
        f"escapes: {result.escapes} of {result.n_samples} sampled closed-loop trajectories "
        "leave the reachable sets (the soundness check: must be 0)"
        + ("; FAILED: these sets are not sound" if result.escapes else "")
    )
    if result.properties:
        lines.append(f"properties over steps 0..{boxes.shape[0] - 1}:")
        for p in result.properties:
            lines.append("  " + explain_property(p, result, p["variable"] in angles))
    t = result.timings_s
    per = t.get("per_step")
    lines.append(
        (f"time: {per:.3f} s per step " if per is not None else "time: ")
        + f"(observation {t.get('observation', 0):.2f} s, policy {t.get('policy', 0):.2f} s, "
        f"dynamics {t.get('dynamics', 0):.2f} s in all); sampled check "
        f"{t.get('sampling', 0):.2f} s"
    )
    return "\n".join(lines)


def _emit(text: str, run_dir: Path, logname: str) -> None:
    """Under Hydra, the job's logger (the console and `<job>.log`); elsewhere, stdout and
    `run_dir/<logname>`."""
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized() and logging.getLogger().handlers:
        for line in text.splitlines() or [""]:
            log.info(line)
        return
    print(text)
    with open(run_dir / logname, "a") as f:
        f.write(text + "\n")


def _log_name(default: str) -> str:
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        return f"{HydraConfig.get().job.name}.log"
    return default


def _write_atomic(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


# -------------------------------------------------------------------------------- job records


def write_job_record(run_dir: Path, record: dict) -> Path:
    """`run_dir/job.json`: one job's row for the sweep's summary (certgym.sweep), with the
    job's number and overrides when Hydra runs it."""
    from hydra.core.hydra_config import HydraConfig

    rec = dict(record)
    if HydraConfig.initialized():
        hc = HydraConfig.get()
        rec.setdefault("job", hc.job.get("num"))
        rec.setdefault("overrides", list(hc.overrides.task))
    rec.setdefault("pid", os.getpid())
    rec.setdefault("load", round(os.getloadavg()[0], 2))  # 1-minute load when the job ended
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / "job.json"
    _write_atomic(path, lambda p: p.write_text(json.dumps(rec, indent=2, default=str) + "\n"))
    return path


def in_multirun() -> bool:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN


def run_app(fn, cfg: DictConfig, app: str):
    """Run `fn(cfg, run_dir)` as a Hydra job: a bad configuration prints `error: ...` on
    stderr and exits with status 2 in a single run; in a multirun the job records the error
    (job.json) and the sweep goes on, and the sweep's summary names it and exits with 2."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf.errors import MissingMandatoryValue

    run_dir = Path(HydraConfig.get().runtime.output_dir)
    started = time.time()
    try:
        try:
            return fn(cfg, run_dir)
        except MissingMandatoryValue as err:
            key = getattr(err, "full_key", None) or "a value"
            raise AppError(
                f"{key} is not set (??? in the config): give it on the command line"
            ) from err
    except Exception as err:  # noqa: BLE001 (a multirun records any job's failure)
        bad_input = isinstance(err, AppError)
        if not in_multirun():
            if not bad_input:
                raise  # an unexpected error: its traceback, as Python gives it
            print(f"error: {err}", file=sys.stderr)
            sys.exit(2)
        # in a multirun the sweep goes on and its summary names this job; an unexpected
        # error (a user's env that raises, say) is recorded by its type and message, with its
        # traceback on stderr
        if bad_input:
            print(f"error: {err}", file=sys.stderr)
        else:
            traceback.print_exc(file=sys.stderr)
        write_job_record(
            run_dir,
            {
                "app": app,
                "status": "error",
                "error": str(err) if bad_input else f"{type(err).__name__}: {err}",
                "started": started,
                "finished": time.time(),
            },
        )
        return None
