"""Sweeps: job records, the summary over a sweep's jobs, the benchmark's tables joined from
records, a failed job named at the end, and the benchmark app's experiments end to end
(slow-marked)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from background import Command

from certgym.benchmark import PAPER_OBS_SECONDS, collect
from certgym.sweep import _parse_launcher, concurrency, read_records, summary_table, write_summary

ROOT = Path(__file__).resolve().parents[1]


def _job(sweep: Path, num: int, **rec) -> None:
    d = sweep / str(num)
    d.mkdir(parents=True)
    (d / "job.json").write_text(json.dumps({"job": num, "overrides": [f"x={num}"], **rec}))


def test_summary_lists_every_job_in_order_with_its_columns(tmp_path):
    _job(tmp_path, 1, app="verify", status="ok", env="cartpole", started=10.0, finished=14.5)
    _job(tmp_path, 0, app="verify", status="ok", env="pendulum", started=10.0, finished=12.0)
    _job(tmp_path, 2, app="verify", status="error", error="horizon must be an integer >= 1")
    recs = read_records(tmp_path)
    assert [r["job"] for r in recs] == [0, 1, 2]
    table = summary_table(recs)
    assert table.splitlines()[0] == "| job | overrides | status | job s | env |"
    assert "| 0 | x=0 | ok | 2 | pendulum |" in table
    assert "| 2 | x=2 | error: horizon must be an integer >= 1 |" in table
    md, js = write_summary(tmp_path, recs)
    assert "3 jobs, 1 failed" in md.read_text()
    assert len(json.loads(js.read_text())["jobs"]) == 3


def test_concurrency_counts_overlapping_jobs():
    recs = [
        {"started": 0, "finished": 10},
        {"started": 5, "finished": 12},
        {"started": 12, "finished": 13},
    ]
    assert concurrency(recs) == 2
    assert concurrency([{"started": 0, "finished": 1}, {"started": 1, "finished": 2}]) == 1


def test_sweep_speed_launchers_are_checked():
    from certgym.apps import AppError

    assert _parse_launcher("serial:1") == ("serial", 1)
    assert _parse_launcher("ray") == ("ray", None)
    with pytest.raises(AppError, match="sweep_speed: unknown launcher 'dask'"):
        _parse_launcher("dask")


def test_the_runtime_table_sits_beside_the_papers(tmp_path):
    sweep = tmp_path / "sweep"
    for k, (env, px, mode, s) in enumerate(
        [
            ("pendulum", 10, "state", 0.01),
            ("pendulum", 10, "paper", 0.02),
            ("acrobot", 100, "state", 0.05),
        ]
    ):
        _job(
            sweep,
            k,
            app="benchmark",
            status="ok",
            experiment="runtime",
            kind="observation",
            env=env,
            px=px,
            observation_mode=mode,
            seconds=s,
            mean_width=0.001,
            sampled_range=0.01,
            paper_seconds=PAPER_OBS_SECONDS[env][px],
            threads=1,
        )
    written = collect(sweep, tmp_path / "out")
    md = (tmp_path / "out" / "runtime.md").read_text()
    assert {p.name for p in written} == {"runtime.md", "runtime.json"}
    assert "| Pendulum | 0.0100 / 0.12 (12x) |  |" in md
    assert "| Acrobot |  | 0.0500 / 26.20 (524x) |" in md
    assert "| Pendulum | 10 | 0.0100 / 0.00100 | 0.0200 / 0.00100 | 0.01000 |" in md
    assert "python verify/benchmark.py -m experiment=runtime" in md


def _run(args, timeout=900):
    cmd = [sys.executable, *args]
    return subprocess.run(
        cmd,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**__import__("os").environ, "CERTGYM_PROGRESS": "0"},
    )


FAILED = Command(
    "failed-multirun",
    lambda d: [
        sys.executable,
        "verify/verify.py",
        "-m",
        "env=pendulum",
        "horizon=0,-1",
        f"hydra.sweep.dir={d / 'sweep'}",
    ],
    env={"CERTGYM_PROGRESS": "0"},
    timeout=900,
)


@FAILED.test
def test_a_multirun_with_failed_jobs_writes_the_summary_and_exits_2():
    """Both jobs fail at the configuration checks (before torch): the sweep goes on, the
    summary names each error, and the process exits with 2."""
    out, d = FAILED.result()
    assert out.returncode == 2, out.stderr[-2000:]
    md = (d / "sweep" / "summary.md").read_text()
    assert "2 jobs, 2 failed" in md
    assert "error: horizon must be an integer >= 1, got 0" in md
    assert "error: horizon must be an integer >= 1, got -1" in md
    assert "error: 2 of 2 jobs failed" in out.stderr


@pytest.mark.slow
def test_the_image_size_experiment_end_to_end(tmp_path):
    """The varying-image-size experiment, shrunk (10 and 12 px, untrained stand-ins, 1 step,
    two settings): its records are joined into the figure and the table."""
    sweep, out_dir = tmp_path / "sweep", tmp_path / "out"
    out = _run(
        [
            "verify/benchmark.py",
            "-m",
            "experiment=image_sizes",
            "image_size=10,12",
            "verify=paper,split",
            "horizon=1",
            "verify.n_samples=20",
            "verify.max_cells=4",
            f"hydra.sweep.dir={sweep}",
            f"out={out_dir}",
        ]
    )
    assert out.returncode == 0, out.stderr[-3000:]
    recs = [r for r in read_records(sweep) if r.get("app") == "benchmark"]
    assert len(recs) == 4 and {r["policy"] for r in recs} == {"untrained"}
    assert {r["setting"] for r in recs} == {"paper", "split"}
    assert all(r["escapes"] == 0 for r in recs)
    assert (out_dir / "image_sizes_acrobot.png").stat().st_size > 10_000
    md = (out_dir / "image_sizes.md").read_text()
    assert md.count("| Acrobot |") == 4 and "untrained" in md
    assert (sweep / "summary.md").exists()
