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
    lines = summary_table(
        [{"job": 0, "dir": "0", "status": "error", "error": "bad:\nfull_key: env"}]
    )
    assert lines.splitlines()[2] == "| 0 |  | error: bad: full_key: env |  |"
    assert len(json.loads(js.read_text())["jobs"]) == 3


def test_a_rerun_into_a_sweep_dir_summarises_only_its_own_jobs(tmp_path, capsys):
    """An earlier run's jobs 0 to 2 are in the directory; the rerun has jobs 0 and 1 only:
    its summary (and exit status) leave out the earlier job 2 and its failure."""
    from omegaconf import OmegaConf

    from certgym.sweep import SweepSummary

    for k in range(3):
        _job(tmp_path, k, app="verify", status="error" if k == 2 else "ok", error="old")
    config = OmegaConf.create({"hydra": {"sweep": {"dir": str(tmp_path)}}})
    cb = SweepSummary()
    cb.on_multirun_start(config)
    for k in range(2):
        rec = {"job": k, "overrides": [f"y={k}"], "app": "verify", "status": "ok"}
        path = tmp_path / str(k) / "job.json"
        tmp = path.with_name("job.json.tmp")
        tmp.write_text(json.dumps(rec))
        tmp.replace(path)  # as write_job_record does
    cb.on_multirun_end(config)  # no failed job of this run: no exit
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [(r["job"], r["overrides"]) for r in summary["jobs"]] == [(0, ["y=0"]), (1, ["y=1"])]
    assert "2 jobs, 0 failed" in (tmp_path / "summary.md").read_text()
    assert "left out 1 job record(s) of an earlier run" in capsys.readouterr().err


def _reach_record(**kw) -> dict:
    rec = dict(
        app="benchmark",
        status="ok",
        experiment="sweep",
        kind="reach",
        env="pendulum",
        px=8,
        setting="quick",
        policy="untrained",
        T=3,
        horizon=3,
        stopped=None,
        state_names=["theta", "theta_dot"],
        angles=["theta"],
        final_box=[[0.0, 0.1], [0.0, 0.5]],
        properties={"theta": "verified", "theta_dot": "unknown@2"},
        slack_upper_T=0.5,
        slack_lower_T=0.25,
        final_cells=4,
        step_s=0.1,
        observation_s=0.01,
        policy_s=0.02,
        dynamics_s=0.03,
        escapes=0,
        n_samples=20,
    )
    return {**rec, **kw}


def test_a_run_stopped_by_its_time_budget_says_so_in_the_tables(tmp_path):
    """Job 1 stopped after 1 of 3 steps: its properties held only to step 1, and both the
    summary and the experiment's table say so, beside job 0, which ran to its horizon."""
    from certgym.benchmark.jobs import _verdict

    p = {"variable": "theta", "bounds": [-1, 1], "status": "unknown", "verified_until": 1}
    assert _verdict(p) == "unknown (in to step 1)"
    assert _verdict({"status": "unknown", "lost_at": 2}) == "unknown@2"
    assert _verdict({"status": "verified"}) == "verified"
    sweep = tmp_path / "sweep"
    _job(sweep, 0, **_reach_record())
    budget = "the time budget (0.5 s) after 1 of 3 steps"
    props = {"theta": _verdict(p), "theta_dot": "unknown (in to step 1)"}
    _job(sweep, 1, **_reach_record(px=10, T=1, stopped=budget, properties=props))
    table = summary_table(read_records(sweep))
    head = table.splitlines()[0]
    assert "| stopped |" in head and "| properties theta | properties theta_dot |" in head
    assert "| verified | unknown@2 |" in table.splitlines()[2]
    assert f"| {budget} |" in table.splitlines()[3]
    assert "| unknown (in to step 1) | unknown (in to step 1) |" in table.splitlines()[3]
    collect(sweep, tmp_path / "out")
    md = (tmp_path / "out" / "sweep.md").read_text()
    assert "| Pendulum | 8 | quick | untrained | 3 | theta" in md
    assert "| Pendulum | 10 | quick | untrained | 1 of 3 (stopped) | theta" in md
    assert "theta: unknown (in to step 1)" in md
    assert "Made by `python verify/benchmark.py -m experiment=sweep` (2 jobs;" in md
    # a sweep of no experiment names none
    for k in (0, 1):
        rec = json.loads((sweep / str(k) / "job.json").read_text())
        (sweep / str(k) / "job.json").write_text(json.dumps({**rec, "experiment": "adhoc"}))
    collect(sweep, tmp_path / "out")
    md = (tmp_path / "out" / "adhoc.md").read_text()
    assert "experiment=adhoc" not in md and "a multirun of `python verify/benchmark.py`" in md


def test_the_reach_set_figure_keeps_every_image_size_of_a_sweep(tmp_path, monkeypatch):
    """reach_sets run at two sizes: one column per env and size, no panel drawn over another."""
    import numpy as np

    import certgym.plotting

    sweep, seen = tmp_path / "sweep", {}
    for k, (px, setting) in enumerate([(8, "paper"), (8, "split"), (10, "paper"), (10, "split")]):
        _job(sweep, k, **_reach_record(experiment="reach_sets", px=px, setting=setting))
        box = [[0.0, 0.1 * (k + 1)], [0.0, 0.5]]
        rec = {"state_names": ["theta", "theta_dot"], "boxes": [box], "initial_box": box}
        (sweep / str(k) / "reach.json").write_text(json.dumps({**rec, "cell_boxes": [[box]]}))
        np.savez(sweep / str(k) / "samples.npz", samples=np.zeros((1, 2, 2)))

    def grid(panels, rows, cols, *args, **kwargs):
        seen.update(panels=panels, rows=rows, cols=cols)
        return certgym.plotting.plt.figure()

    monkeypatch.setattr(certgym.plotting, "reach_grid_figure", grid)
    collect(sweep, tmp_path / "out")
    assert seen["cols"] == ["Pendulum, 8 px", "Pendulum, 10 px"]
    assert seen["rows"] == ["paper", "split"]
    widths = {k: v.boxes[0][0][1] for k, v in seen["panels"].items()}
    assert widths == pytest.approx(
        {
            ("paper", "Pendulum, 8 px"): 0.1,
            ("split", "Pendulum, 8 px"): 0.2,
            ("paper", "Pendulum, 10 px"): 0.3,
            ("split", "Pendulum, 10 px"): 0.4,
        }
    )


def _started_only(sweep: Path, num: int, overrides: list[str]) -> None:
    """A job directory as Hydra leaves it when the job dies before writing its record."""
    d = sweep / str(num) / ".hydra"
    d.mkdir(parents=True)
    (d / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    (d / "hydra.yaml").write_text(f"hydra:\n  job:\n    num: {num}\n")


def test_collect_summarises_the_sweep_and_names_a_job_that_left_no_record(tmp_path, capsys):
    """`collect=DIR` on a sweep whose job 1 was killed (its .hydra/ is there, no job.json):
    summary.md and the tables are written, the job is named as failed and the exit is 2."""
    import importlib.util

    from omegaconf import OmegaConf

    from certgym.sweep import NO_RECORD

    sweep = tmp_path / "sweep"
    _job(sweep, 0, **_reach_record())
    _started_only(sweep, 1, ["env=acrobot", "image_size=10"])
    recs = read_records(sweep)
    assert [(r["job"], r["status"]) for r in recs] == [(0, "ok"), (1, "error")]
    assert recs[1]["overrides"] == ["env=acrobot", "image_size=10"] and recs[1]["dir"] == "1"
    spec = importlib.util.spec_from_file_location("benchmark_app", ROOT / "verify/benchmark.py")
    app = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(app)
    cfg = OmegaConf.create(
        {"collect": str(sweep), "out": str(tmp_path / "out"), "sweep_speed": None}
    )
    with pytest.raises(SystemExit) as err:
        app.job(cfg, tmp_path / "run")
    assert err.value.code == 2
    md = (sweep / "summary.md").read_text()
    assert (
        "2 jobs, 1 failed" in md and f"| 1 | env=acrobot image_size=10 | error: {NO_RECORD}" in md
    )
    assert (tmp_path / "out" / "sweep.md").exists()
    assert f"error: 1 of 2 jobs failed (job 1: {NO_RECORD})" in capsys.readouterr().err


def test_collect_joins_the_jobs_the_multirun_counted(tmp_path, capsys):
    """`collect=DIR` on a reused sweep dir: job 1's failed record is an earlier run's, which
    the multirun's own summary left out; collect leaves it out too (no exit 2)."""
    import importlib.util

    from omegaconf import OmegaConf

    sweep = tmp_path / "sweep"
    _job(sweep, 0, **_reach_record())
    _job(sweep, 1, app="benchmark", status="error", error="an earlier run's failure")
    write_summary(sweep, [r for r in read_records(sweep) if r["dir"] == "0"])
    spec = importlib.util.spec_from_file_location("benchmark_app", ROOT / "verify/benchmark.py")
    app = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(app)
    cfg = OmegaConf.create(
        {"collect": str(sweep), "out": str(tmp_path / "out"), "sweep_speed": None}
    )
    app.job(cfg, tmp_path / "run")  # would exit with 2 if it counted job 1
    assert "1 job, 0 failed" in (sweep / "summary.md").read_text()
    assert "earlier run" not in capsys.readouterr().err


def test_a_rerun_leaves_out_an_earlier_runs_unrecorded_job(tmp_path):
    """A job directory an earlier run left without a record is not this run's failure."""
    from omegaconf import OmegaConf

    from certgym.sweep import SweepSummary

    _started_only(tmp_path, 1, ["x=1"])
    config = OmegaConf.create({"hydra": {"sweep": {"dir": str(tmp_path)}}})
    cb = SweepSummary()
    cb.on_multirun_start(config)
    _job(tmp_path, 0, app="verify", status="ok")
    cb.on_multirun_end(config)  # would exit with 2 if it counted the earlier job 1
    assert "1 job, 0 failed" in (tmp_path / "summary.md").read_text()


def test_a_rerun_job_that_writes_no_record_is_not_taken_for_its_old_one(tmp_path):
    """Job 0 has an earlier run's record; this run starts it again (Hydra rewrites its
    .hydra/) and it writes none: it is a failure of this run, not the old success."""
    from omegaconf import OmegaConf

    from certgym.sweep import NO_RECORD, SweepSummary

    _started_only(tmp_path, 0, ["x=0"])
    old = {"job": 0, "overrides": ["x=0"], "app": "verify", "status": "ok"}
    (tmp_path / "0" / "job.json").write_text(json.dumps(old))
    config = OmegaConf.create({"hydra": {"sweep": {"dir": str(tmp_path)}}})
    cb = SweepSummary()
    cb.on_multirun_start(config)
    tmp = tmp_path / "0" / ".hydra" / "new.yaml"
    tmp.write_text("- x=0\n")
    tmp.replace(tmp_path / "0" / ".hydra" / "overrides.yaml")  # Hydra starts the job again
    with pytest.raises(SystemExit) as err:
        cb.on_multirun_end(config)
    assert err.value.code == 2
    (rec,) = json.loads((tmp_path / "summary.json").read_text())["jobs"]
    assert rec["error"] == NO_RECORD and rec["job"] == 0


def test_concurrency_counts_overlapping_jobs():
    recs = [
        {"started": 0, "finished": 10},
        {"started": 5, "finished": 12},
        {"started": 12, "finished": 13},
    ]
    assert concurrency(recs) == 2
    assert concurrency([{"started": 0, "finished": 1}, {"started": 1, "finished": 2}]) == 1


def test_sweep_speed_compares_with_serial_wherever_it_is_listed(tmp_path, monkeypatch):
    """`serial:1` listed before `serial`: the speed-ups are still against serial with torch's
    own threads (and the 1-thread column against `serial:1`). The sweeps are faked: each
    writes two job records and takes a set time on a fake clock."""
    import subprocess as sp
    import time

    from omegaconf import OmegaConf

    from certgym.sweep import sweep_speed

    seconds = {"serial_1t": 12.0, "serial": 8.0, "joblib": 4.0}
    clock, real_run = [0.0], sp.run

    def fake_run(cmd, **kwargs):
        dirs = [a.split("=", 1)[1] for a in cmd if str(a).startswith("hydra.sweep.dir=")]
        if not dirs:  # not a sweep (the machine's description)
            return real_run(cmd, **kwargs)
        d = Path(dirs[0])
        threads = 1 if d.name != "serial" else 2
        for k in range(2):
            _job(d, k, app="benchmark", status="ok", threads=threads, started=0, finished=1)
        clock[0] += seconds[d.name]
        return sp.CompletedProcess(cmd, 0)

    monkeypatch.setattr(sp, "run", fake_run)
    monkeypatch.setattr(time, "perf_counter", lambda: clock[0])
    cfg = OmegaConf.create(
        {"sweep_speed": ["serial:1", "serial", "joblib"], "sweep_args": [], "out": str(tmp_path)}
    )
    one, serial, joblib = sweep_speed(cfg)["rows"]
    assert serial["speedup"] == 1.0 and one["speedup"] == 8.0 / 12.0
    assert joblib["speedup"] == 2.0 and joblib["speedup_1t"] == 3.0
    md = (tmp_path / "sweep_speed.md").read_text()
    assert "| joblib | 2 | [1] | 4.0 | 2.0 |" in md and "| 2.00x | 3.00x |" in md
    assert "Here that ceiling is 2 x 8.0 / 12.0 = 1.33x." in md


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
