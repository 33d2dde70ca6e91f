"""Multirun sweeps: the per-job records, the summary over a sweep's jobs, and the callback.

Holds `read_records` (every job's `job.json` under a sweep directory, in job order),
`summary_table` (the markdown table of a sweep: one row per job, its overrides, status,
run time and the app's own columns), `write_summary` (`summary.md` and `summary.json` in the
sweep directory) and `SweepSummary`, the Hydra callback the apps register (conf/*_app.yaml,
`hydra.callbacks.summary`): at the end of a multirun, whichever launcher ran it, it writes the
summary, lets the benchmark app join the records into its tables and figures
(`collect=true`), and exits with status 2 naming the failed jobs, if any.

Every app writes its job's record through `certgym.apps.write_job_record`; a failed job
records its one-line error instead of stopping the sweep. A rerun into an existing sweep
directory is summarised over its own jobs: the records an earlier run left there, and this one
did not write again, are left out. `sweep_speed` times the benchmark
app's `sweep` experiment under each launcher, one after another, and writes
results/sweep_speed.md (`python verify/benchmark.py 'sweep_speed=[serial,serial:1,joblib,ray]'`).
Torch-free.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from hydra.experimental.callback import Callback

from certgym.apps.config import AppError, _plain

# bookkeeping keys of a job record that are not table columns
_META = ("app", "status", "error", "started", "finished", "pid", "job", "overrides", "host", "load")


NO_RECORD = (
    "no job record: the job stopped before writing its job.json (killed, or an unexpected "
    "error); see the log in its directory"
)


def _unrecorded(job_dir: Path) -> dict:
    """The record of a job Hydra started in `job_dir` (its .hydra/ is there) that wrote none."""
    import yaml

    rec: dict = {"status": "error", "error": NO_RECORD}
    try:
        rec["overrides"] = list(yaml.safe_load((job_dir / ".hydra/overrides.yaml").read_text()))
        num = yaml.safe_load((job_dir / ".hydra/hydra.yaml").read_text())["hydra"]["job"]["num"]
        if isinstance(num, int):
            rec["job"] = num
    except (OSError, yaml.YAMLError, KeyError, TypeError):
        pass
    return rec


def read_records(sweep_dir) -> list[dict]:
    """The `job.json` of every job under `sweep_dir` (any depth), sorted by job number then
    path; each gets `dir`, its job directory relative to the sweep. A job directory Hydra
    started (it holds .hydra/overrides.yaml) without a job.json is a failed job (`NO_RECORD`)."""
    sweep_dir = Path(sweep_dir)
    out = []
    for p in sorted(sweep_dir.rglob("job.json")):
        try:
            rec = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as err:
            rec = {"status": "error", "error": f"unreadable job record {p}: {err}"}
        rec["dir"] = str(p.parent.relative_to(sweep_dir))
        out.append(rec)
    for p in sorted(sweep_dir.rglob(".hydra/overrides.yaml")):
        job_dir = p.parent.parent
        if job_dir != sweep_dir and not (job_dir / "job.json").exists():
            out.append({**_unrecorded(job_dir), "dir": str(job_dir.relative_to(sweep_dir))})

    def key(r):
        j = r.get("job")
        return (j if isinstance(j, int) else 10**9, r["dir"])

    return sorted(out, key=key)


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}"
    return " ".join(str(v).split("\n")).replace("|", "\\|")  # one table row per job


def _scalar(v) -> bool:
    return v is None or isinstance(v, (str, int, float, bool))


def _columns(r: dict) -> dict:
    """A record's table columns: its scalars, and each dict of scalars (the benchmark's
    `properties`) as one column per key, `properties theta`."""
    out = {}
    for k, v in r.items():
        if k in _META or k == "dir":
            continue
        if _scalar(v):
            out[k] = v
        elif isinstance(v, dict) and all(_scalar(x) for x in v.values()):
            out.update({f"{k} {sub}": x for sub, x in v.items()})
    return out


def summary_table(records: list[dict]) -> str:
    """A markdown table: job, overrides, status, the job's wall seconds, then every scalar
    column of the records (in order of first appearance; a dict of scalars, one column per
    key); a failed job shows its error."""
    cols: list[str] = []
    rows = [_columns(r) for r in records]
    for row in rows:
        for k in row:
            if k not in cols:
                cols.append(k)
    head = ["job", "overrides", "status", "job s", *cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r, cells in zip(records, rows, strict=True):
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
            *[_cell(cells.get(c)) for c in cols],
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
        f"{len(records)} job{'' if len(records) == 1 else 's'}, {len(failed)} failed"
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


def summarised_dirs(sweep_dir) -> set[str] | None:
    """The job directories (relative to the sweep) that the sweep's own summary counted
    (summary.json, written at the end of its multirun), or None where there is none."""
    try:
        jobs = json.loads((Path(sweep_dir) / "summary.json").read_text())["jobs"]
        return {str(j["dir"]) for j in jobs}
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _record_stamps(sweep_dir: Path) -> dict[Path, tuple[int, int]]:
    """{path: (inode, mtime in ns)} of every job.json and job's .hydra/overrides.yaml under
    `sweep_dir`: a file written again (job records are replaced atomically) gets a new stamp."""
    out = {}
    files = [*sweep_dir.rglob("job.json"), *sweep_dir.rglob(".hydra/overrides.yaml")]
    for p in files if sweep_dir.is_dir() else ():
        try:
            st = p.stat()
        except OSError:
            continue
        out[p] = (st.st_ino, st.st_mtime_ns)
    return out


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
        self._before: dict[Path, tuple[int, int]] = {}

    def on_multirun_start(self, config, **kwargs) -> None:
        # the records an earlier run left in this sweep directory (a rerun into it): the
        # summary leaves out those this run does not write again
        self._before = _record_stamps(Path(str(config.hydra.sweep.dir)))

    def on_multirun_end(self, config, **kwargs) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        records, stale = [], 0
        now = _record_stamps(sweep_dir)

        def unchanged(p: Path) -> bool:
            return p in self._before and now.get(p) == self._before[p]

        for r in read_records(sweep_dir):
            job_dir = sweep_dir / r["dir"]
            started = not unchanged(job_dir / ".hydra" / "overrides.yaml")
            if r.get("error") != NO_RECORD and unchanged(job_dir / "job.json"):
                if started and (job_dir / ".hydra").is_dir():  # this run's job wrote none
                    records.append({**_unrecorded(job_dir), "dir": r["dir"]})
                else:
                    stale += 1
            elif r.get("error") == NO_RECORD and not started:
                stale += 1
            else:
                records.append(r)
        if stale:
            print(
                f"sweep summary: left out {stale} job record(s) of an earlier run in {sweep_dir}",
                file=sys.stderr,
            )
        md, js = write_summary(sweep_dir, records)
        print(f"sweep summary: {md} and {js.name}", file=sys.stderr)
        if self.collect:
            from certgym.benchmark import collect

            out = config.get("out") or sweep_dir
            for path in collect(sweep_dir, out, records=records):
                print(f"wrote {path}", file=sys.stderr)
        exit_if_failed(records)


def exit_if_failed(records: list[dict]) -> None:
    """Name the failed jobs of a sweep on stderr and exit with status 2, if there are any."""
    failed = [r for r in records if r.get("status") != "ok"]
    if failed:
        names = "; ".join(f"job {r.get('job', r['dir'])}: {r.get('error', '')}" for r in failed)
        print(f"error: {len(failed)} of {len(records)} jobs failed ({names})", file=sys.stderr)
        sys.exit(2)


# ------------------------------------------------------------------------- launcher timing

SPEED_LAUNCHERS = ("serial", "joblib", "ray", "submitit_local")


def _parse_launcher(entry) -> tuple[str, int | None]:
    """'joblib' or 'serial:1' (a launcher, and the torch threads per job it is timed with)."""
    name, _, threads = str(entry).partition(":")
    if name not in SPEED_LAUNCHERS:
        raise AppError(f"sweep_speed: unknown launcher {name!r}; choose from {SPEED_LAUNCHERS}")
    if threads and not threads.isdigit():
        raise AppError(f"sweep_speed: threads after ':' must be an integer, got {entry!r}")
    return name, int(threads) if threads else None


def concurrency(records: list[dict]) -> int:
    """The most jobs whose [started, finished] intervals overlap at one moment."""
    events = []
    for r in records:
        if isinstance(r.get("started"), (int, float)) and isinstance(
            r.get("finished"), (int, float)
        ):
            events += [(r["started"], 1), (r["finished"], -1)]
    best = cur = 0
    for _, d in sorted(events, key=lambda e: (e[0], e[1])):
        cur += d
        best = max(best, cur)
    return best


def sweep_speed(cfg) -> dict:
    """Time `python verify/benchmark.py -m experiment=sweep` under each launcher of
    `cfg.sweep_speed`, one after another in this run, and write sweep_speed.md/.json to `out`
    (default results/)."""
    import os
    import subprocess
    import sys

    from hydra.core.hydra_config import HydraConfig

    from certgym.apps.config import _abs
    from certgym.sweep import read_records

    launchers = [_parse_launcher(e) for e in _plain(cfg.sweep_speed)]
    extra = [str(a) for a in (_plain(cfg.sweep_args) or [])]
    out = _abs(str(cfg.out or "results"))
    script = Path(sys.argv[0]).resolve()
    cwd = HydraConfig.get().runtime.cwd if HydraConfig.initialized() else os.getcwd()
    work = Path(HydraConfig.get().runtime.output_dir) if HydraConfig.initialized() else out
    rows = []
    for name, threads in launchers:
        tag = name + (f"_{threads}t" if threads else "")
        d = work / "sweeps" / tag
        cmd = [
            sys.executable,
            str(script),
            "-m",
            "experiment=sweep",
            f"hydra/launcher={name}",
            f"hydra.sweep.dir={d}",
            f"out={d}",
            *extra,
        ]
        if threads:
            cmd.append(f"threads={threads}")
        print(f"timing {tag}: {' '.join(cmd[1:])}", file=sys.stderr)
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        with open(work / f"{tag}.log", "w") as logf:
            proc = subprocess.run(cmd, cwd=cwd, stdout=logf, stderr=subprocess.STDOUT)
        wall = time.perf_counter() - t0
        load1 = os.getloadavg()[0]
        recs = [r for r in read_records(d) if r.get("app") == "benchmark"]
        ok = [r for r in recs if r.get("status") == "ok"]
        rows.append(
            {
                "launcher": name,
                "threads_asked": threads,
                "threads": sorted({r.get("threads") for r in ok}),
                "returncode": proc.returncode,
                "jobs": len(ok),
                "wall_s": wall,
                "job_s_sum": sum(r["finished"] - r["started"] for r in ok),
                "max_parallel": concurrency(ok),
                "pids": len({r.get("pid") for r in ok}),
                "load": [round(load0, 1), round(load1, 1)],
                "command": " ".join(["python", "verify/benchmark.py", *cmd[2:]]),
            }
        )
    # the baselines: serial with torch's own threads, and serial on one thread (as asked
    # with `serial:1`, or as it ran), wherever they are in the list
    serial = [r for r in rows if r["launcher"] == "serial" and r["returncode"] == 0]
    base = next((r["wall_s"] for r in serial if r["threads_asked"] is None), None)
    base1 = next((r["wall_s"] for r in serial if r["threads_asked"] == 1), None) or next(
        (r["wall_s"] for r in serial if r["threads"] == [1]), None
    )
    for r in rows:
        ok = r["returncode"] == 0
        r["speedup"] = base / r["wall_s"] if base and ok else None
        r["speedup_1t"] = base1 / r["wall_s"] if base1 and ok else None
    from certgym.utils import machine_info

    lines = [
        "# Sweep speed: the three-env, three-size benchmark sweep under each launcher",
        "",
        "`python verify/benchmark.py -m experiment=sweep` (conf/experiment/sweep.yaml: 9 reach",
        "jobs, CartPole, Pendulum and Acrobot at 25, 50 and 100 px, "
        + (f"with {' '.join(extra)}" if extra else "the quick verifier setting, T = 4")
        + "),",
        "timed end to end (process start to exit: imports, worker or cluster start-up, the jobs,",
        "the summary) under each launcher, one after another in one run of",
        f"`python verify/benchmark.py sweep_speed=[{','.join(map(str, _plain(cfg.sweep_speed)))}]"
        + (" 'sweep_args=[" + ",".join(f'"{a}"' for a in extra) + "]'" if extra else "")
        + "`.",
        "`max parallel` is the most jobs running at one moment, from the jobs' own records",
        "(start and end times); `threads` the torch threads each job ran with.",
        "",
        f"Machine: {machine_info()}."
        + (
            " It was shared with other work while this ran (load above the core count), so"
            " the figures are indicative; the goal is judged on them as they are."
            if max(max(r["load"]) for r in rows) > (os.cpu_count() or 1)
            else " Its load average stayed below the core count (a quiet machine)."
        ),
        "",
        "`load` is the machine's 1-minute load average before and after each run (2 cores:",
        "above 2, other work was competing for them).",
        "",
        "| launcher | jobs | threads per job | wall s | sum of job s | max parallel | "
        "processes | load | speed-up vs serial | vs serial, 1 thread |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def x(v):
        return f"{v:.2f}x" if v else ""

    for r in rows:
        sp = x(r["speedup"]) if r["returncode"] == 0 else "failed"
        lines.append(
            f"| {r['launcher']} | {r['jobs']} | {r['threads']} | {r['wall_s']:.1f} | "
            f"{r['job_s_sum']:.1f} | {r['max_parallel']} | {r['pids']} | "
            f"{r['load'][0]} / {r['load'][1]} | {sp} | {x(r['speedup_1t'])} |"
        )
    goal = [r for r in rows if r["launcher"] in ("joblib", "ray")]
    if base and goal:
        met = [
            f"{r['launcher']} {'met' if (r['speedup'] or 0) >= 1.5 else 'NOT met'}" for r in goal
        ]
        lines += ["", f"Goal (>= 1.5x faster than serial): {', '.join(met)}."]
    lines += [
        "",
        "How to read it: `serial` runs each job with torch's default threads (one per core),",
        "the way a plain multirun does; a parallel launcher runs one job per core, each with",
        "one thread. On free cores the serial run already uses both cores inside each job",
        "(torch's intra-op threads), so two jobs at once gain only what those threads lose:",
        "two 1-thread jobs can at best halve the 1-thread serial time, a speed-up over serial",
        "of at most 2 x (serial wall s) / (1-thread serial wall s). On busy cores (load above",
        "the core count) extra threads slow torch's small matrix products down instead, and",
        "much of a launcher's gain is that of one thread per job. Each launcher also pays a",
        "fixed start-up (joblib's worker processes and their imports, a local Ray cluster),",
        "which only jobs of some seconds each amortise: compare `wall s` with `sum of job s`.",
    ]
    if base and base1:
        lines += [
            "",
            f"Here that ceiling is 2 x {base:.1f} / {base1:.1f} = {2 * base / base1:.2f}x.",
        ]
    lines += ["", "Commands:", ""] + [f"    {r['command']}" for r in rows]
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep_speed.md").write_text("\n".join(lines) + "\n")
    (out / "sweep_speed.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(f"wrote {out / 'sweep_speed.md'}", file=sys.stderr)
    return {"rows": rows}
