"""Multirun sweeps: the per-job records, the summary over a sweep's jobs, and the callback.

Holds `read_records` (every job's `job.json` under a sweep directory, in job order),
`summary_table` (the markdown table of a sweep: one row per job, its overrides, status,
run time and the app's own columns), `write_summary` (`summary.md` and `summary.json` in the
sweep directory) and `SweepSummary`, the Hydra callback the apps register (conf/*_app.yaml,
`hydra.callbacks.summary`): at the end of a multirun, whichever launcher ran it, it writes the
summary, lets the benchmark app join the records into its tables and figures
(`collect=true`), and exits with status 2 naming the failed jobs, if any.

Every app writes its job's record through `certgym.apps.write_job_record`; a failed job
records its one-line error instead of stopping the sweep. Torch-free.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from hydra.experimental.callback import Callback

# bookkeeping keys of a job record that are not table columns
_META = ("app", "status", "error", "started", "finished", "pid", "job", "overrides", "host")


def read_records(sweep_dir) -> list[dict]:
    """The `job.json` of every job under `sweep_dir` (any depth), sorted by job number then
    path; each gets `dir`, its job directory relative to the sweep."""
    sweep_dir = Path(sweep_dir)
    out = []
    for p in sorted(sweep_dir.rglob("job.json")):
        try:
            rec = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as err:
            rec = {"status": "error", "error": f"unreadable job record {p}: {err}"}
        rec["dir"] = str(p.parent.relative_to(sweep_dir))
        out.append(rec)

    def key(r):
        j = r.get("job")
        return (j if isinstance(j, int) else 10**9, r["dir"])

    return sorted(out, key=key)


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v).replace("|", "\\|")


def _scalar(v) -> bool:
    return v is None or isinstance(v, (str, int, float, bool))


def summary_table(records: list[dict]) -> str:
    """A markdown table: job, overrides, status, the job's wall seconds, then every scalar
    column of the records (in order of first appearance); a failed job shows its error."""
    cols: list[str] = []
    for r in records:
        for k, v in r.items():
            if k not in _META and k != "dir" and _scalar(v) and k not in cols:
                cols.append(k)
    head = ["job", "overrides", "status", "job s", *cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in records:
        secs = None
        if isinstance(r.get("started"), (int, float)) and isinstance(
            r.get("finished"), (int, float)
        ):
            secs = r["finished"] - r["started"]
        status = r.get("status", "?")
        if status == "error":
            status = f"error: {r.get('error', '')}"
        row = [
            _cell(r.get("job", r["dir"])),
            _cell(" ".join(r.get("overrides") or [])),
            _cell(status),
            _cell(None if secs is None else round(secs, 2)),
            *[_cell(r.get(c)) for c in cols],
        ]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def write_summary(sweep_dir, records: list[dict] | None = None) -> tuple[Path, Path]:
    """`summary.md` and `summary.json` over the sweep's jobs; returns their paths."""
    sweep_dir = Path(sweep_dir)
    records = read_records(sweep_dir) if records is None else records
    starts = [r["started"] for r in records if isinstance(r.get("started"), (int, float))]
    ends = [r["finished"] for r in records if isinstance(r.get("finished"), (int, float))]
    failed = [r for r in records if r.get("status") != "ok"]
    lines = [
        f"# Sweep summary: {sweep_dir}",
        "",
        f"{len(records)} jobs, {len(failed)} failed"
        + (
            f"; {max(ends) - min(starts):.1f} s from the first start to the last end"
            if starts and ends
            else ""
        )
        + ". Each job's directory holds its full record (job.json) and outputs.",
        "",
        summary_table(records),
    ]
    md, js = sweep_dir / "summary.md", sweep_dir / "summary.json"
    sweep_dir.mkdir(parents=True, exist_ok=True)
    md.write_text("\n".join(lines) + "\n")
    js.write_text(
        json.dumps({"sweep_dir": str(sweep_dir), "jobs": records}, indent=2, default=str) + "\n"
    )
    return md, js


class SweepSummary(Callback):
    """Hydra callback: at the end of a multirun, `summary.md`/`summary.json` in the sweep
    directory, then (with `collect`) the benchmark's tables and figures; exits with status 2
    when a job failed.

    Args:
        collect: join the records into the benchmark tables and figures
            (`certgym.benchmark.collect`), written to the config's `out` or the sweep dir.
    """

    def __init__(self, collect: bool = False) -> None:
        self.collect = collect

    def on_multirun_end(self, config, **kwargs) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        records = read_records(sweep_dir)
        md, js = write_summary(sweep_dir, records)
        print(f"sweep summary: {md} and {js.name}", file=sys.stderr)
        if self.collect:
            from certgym.benchmark import collect

            out = config.get("out") or sweep_dir
            for path in collect(sweep_dir, out, records=records):
                print(f"wrote {path}", file=sys.stderr)
        failed = [r for r in records if r.get("status") != "ok"]
        if failed:
            names = "; ".join(f"job {r.get('job', r['dir'])}: {r.get('error', '')}" for r in failed)
            print(f"error: {len(failed)} of {len(records)} jobs failed ({names})", file=sys.stderr)
            sys.exit(2)
