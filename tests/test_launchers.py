"""Hydra launchers: every config in conf/hydra/launcher/ composes with every app (and matches
its plugin's schema where the plugin is installed); real multiruns with joblib (jobs overlap in
time, read from their own records), Ray (a local cluster started by the test and shut down
after it) and submitit_local (slow-marked)."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from certgym.sweep import read_records
from certgym.utils import THREAD_VARS

ROOT = Path(__file__).resolve().parents[1]
CONF = str(ROOT / "conf")
LAUNCHERS = {
    "serial": "hydra._internal.core_plugins.basic_launcher.BasicLauncher",
    "joblib": "hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher",
    "ray": "hydra_plugins.hydra_ray_launcher.ray_launcher.RayLauncher",
    "submitit_local": "hydra_plugins.hydra_submitit_launcher.submitit_launcher.LocalLauncher",
    "submitit_slurm": "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher",
}
SCHEMAS = {  # the plugin's dataclass each config must match, where the plugin is installed
    "joblib": ("hydra_plugins.hydra_joblib_launcher.config", "JobLibLauncherConf"),
    "ray": ("hydra_plugins.hydra_ray_launcher._config", "RayLauncherConf"),
    "submitit_local": ("hydra_plugins.hydra_submitit_launcher.config", "LocalQueueConf"),
    "submitit_slurm": ("hydra_plugins.hydra_submitit_launcher.config", "SlurmQueueConf"),
}


def _compose(app, overrides):
    with initialize_config_dir(config_dir=CONF, version_base=None):
        return compose(config_name=app, overrides=overrides, return_hydra_config=True)


def test_the_launcher_folder_holds_exactly_these():
    names = sorted(p.stem for p in (ROOT / "conf/hydra/launcher").glob("*.yaml"))
    assert names == sorted(LAUNCHERS)


def test_every_plugin_launcher_names_its_plugin_and_every_module_is_the_configs():
    from certgym.apps.config import LAUNCHER_PLUGINS

    assert sorted(LAUNCHER_PLUGINS) == sorted(set(LAUNCHERS) - {"serial"})
    for name, (module, _, _) in LAUNCHER_PLUGINS.items():
        assert LAUNCHERS[name].startswith(module + ".")


@pytest.mark.parametrize("prefix", ["", "+"])
def test_a_launcher_without_its_plugin_is_one_line_not_hydras_traceback(
    prefix, monkeypatch, capsys
):
    """A multirun with `hydra/launcher=submitit_local` and without hydra-submitit-launcher:
    Hydra fails with a traceback before any app code runs, so the scripts check first
    (`check_launcher`) and stop with one line naming the plugin and its extra; installed
    plugins, single runs and Hydra's --cfg, --help and --info pass."""
    import importlib.util

    from certgym.apps import check_launcher

    real = importlib.util.find_spec
    gone = "hydra_plugins.hydra_submitit_launcher"
    monkeypatch.setattr(importlib.util, "find_spec", lambda m: None if m == gone else real(m))
    for pick, run in [
        (f"{prefix}hydra/launcher=submitit_local", "-m"),
        (f"{prefix}hydra/launcher='submitit_local'", "--multirun"),
        (f"{prefix}hydra/launcher@hydra.launcher=submitit_local", "hydra.mode=MULTIRUN"),
    ]:
        with pytest.raises(SystemExit) as err:
            check_launcher(["env=pendulum", pick, run])
        assert err.value.code == 2
        assert capsys.readouterr().err == (
            "error: hydra/launcher=submitit_local needs Hydra's hydra-submitit-launcher "
            'plugin, which is not installed: pip install -e ".[slurm]"\n'
        )
    # a single run and Hydra's own looks at the config never start the launcher
    for extra in ([], ["-m", "--cfg", "hydra"], ["-m", "--help"], ["-m", "--info=all"]):
        check_launcher(["env=pendulum", "hydra/launcher=submitit_local", *extra])
    check_launcher(["-m", "hydra/launcher=serial", "hydra/launcher=joblib", "env=pendulum"])
    assert capsys.readouterr().err == ""
    for script in ("verify/verify.py", "train/train.py", "verify/benchmark.py"):
        text = (ROOT / script).read_text()
        assert re.search(r'"__main__":\n    check_launcher\(\).*\n    main\(\)', text), script


@pytest.mark.parametrize("app", ["verify_app", "train_app", "benchmark_app"])
@pytest.mark.parametrize("launcher", sorted(LAUNCHERS))
def test_every_launcher_config_composes(app, launcher):
    cfg = _compose(app, [f"hydra/launcher={launcher}"])
    assert cfg.hydra.launcher._target_ == LAUNCHERS[launcher]
    assert cfg.hydra.callbacks.summary._target_ == "certgym.sweep.SweepSummary"
    if launcher == "joblib":
        assert cfg.hydra.launcher.n_jobs == 2
    if launcher == "ray":
        # present (null), so hydra-ray-launcher's own default does not break init.address=...
        assert "object_store_memory" in cfg.hydra.launcher.ray.init
        assert cfg.hydra.launcher.ray.init.object_store_memory is None
        assert cfg.hydra.launcher.ray.remote.num_cpus == 1


@pytest.mark.parametrize("launcher", sorted(SCHEMAS))
def test_launcher_configs_have_the_plugins_fields(launcher):
    module, name = SCHEMAS[launcher]
    schema = getattr(pytest.importorskip(module), name)
    cfg = _compose("verify_app", [f"hydra/launcher={launcher}"])
    fields = {f.name for f in dataclasses.fields(schema)}
    assert set(cfg.hydra.launcher) == fields


def test_a_launcher_overrides_on_the_command_line():
    cfg = _compose("verify_app", ["hydra/launcher=joblib", "hydra.launcher.n_jobs=3"])
    assert cfg.hydra.launcher.n_jobs == 3
    cfg = _compose("verify_app", ["hydra/launcher=ray", "hydra.launcher.ray.init.address=auto"])
    assert cfg.hydra.launcher.ray.init.address == "auto"


# --------------------------------------------------------------------------- real multiruns


def _tiny_sweep(launcher: str, sweep: Path, extra=(), env=None):
    """Two tiny benchmark jobs (the observation bound of Pendulum at 8 and 10 px)."""
    cmd = [
        sys.executable,
        "verify/benchmark.py",
        "-m",
        "bench.kind=observation",
        "bench.figure=false",
        "bench.repeat=1",
        "bench.width_samples=50",
        "env=pendulum",
        "image_size=8,10",
        f"hydra/launcher={launcher}",
        f"hydra.sweep.dir={sweep}",
        *extra,
    ]
    if env is None:  # the jobs' threads come from the launcher, not from the suite's own cap
        env = {k: v for k, v in os.environ.items() if k not in THREAD_VARS}
        env["CERTGYM_PROGRESS"] = "0"
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900, env=env)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-3000:]
    recs = [r for r in read_records(sweep) if r.get("app") == "benchmark"]
    assert sorted(r["px"] for r in recs) == [8, 10] and all(r["status"] == "ok" for r in recs)
    summary = json.loads((sweep / "summary.json").read_text())
    assert len(summary["jobs"]) == 2 and (sweep / "summary.md").exists()
    return recs, out


@pytest.mark.slow
def test_joblib_multirun_runs_two_jobs_at_once(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")
    # without OMP_NUM_THREADS in the environment, loky sets it in its workers
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    recs, _ = _tiny_sweep("joblib", tmp_path / "sweep", env=env)
    a, b = recs
    assert a["pid"] != b["pid"] and os.getpid() not in (a["pid"], b["pid"])
    # the two jobs' own [start, end] intervals overlap: they ran in parallel
    assert max(a["started"], b["started"]) < min(a["finished"], b["finished"])
    # loky's workers cap the threads at cores // n_jobs, and the app applied it to torch
    assert {r["threads"] for r in recs} == {max((os.cpu_count() or 1) // 2, 1)}


@pytest.mark.slow
def test_ray_multirun_on_a_local_cluster_started_by_the_test(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_ray_launcher")
    ray = pytest.importorskip("ray")
    assert not ray.is_initialized()
    tmp = tempfile.mkdtemp(prefix="cgray", dir="/tmp")  # short: Ray's socket paths are limited
    ctx = ray.init(num_cpus=2, include_dashboard=False, _temp_dir=tmp, log_to_driver=False)
    try:
        address = ctx.address_info["address"]
        recs, _ = _tiny_sweep(
            "ray", tmp_path / "sweep", [f"hydra.launcher.ray.init.address={address}"]
        )
        assert all(r["pid"] != os.getpid() for r in recs)
        assert {r["threads"] for r in recs} == {1}  # remote.num_cpus=1: OMP_NUM_THREADS=1
    finally:
        ray.shutdown()
    assert not ray.is_initialized()


@pytest.mark.slow
def test_submitit_local_multirun(tmp_path):
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    recs, _ = _tiny_sweep("submitit_local", tmp_path / "sweep")
    assert len({r["pid"] for r in recs}) == 2  # each job its own process
    assert (tmp_path / "sweep" / ".submitit").is_dir()
    assert {r["threads"] for r in recs} == {1}  # cpus_per_task=1
