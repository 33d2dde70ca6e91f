"""The work behind the Hydra apps `verify/verify.py`, `train/train.py` and `verify/benchmark.py`.

Holds `verify` (load a shipped or given SB3 policy, check it fits the environment, run the
reachability analysis and write reach.json, reach.png, samples.npz and verify.log), `train`
(PPO on a pixel environment, with the checks a user needs), `EnvParts` and `env_parts` (the
scene, system and wrapped env of a built-in environment, or of a user's through the config
entry `env.factory`, a Hydra `_target_`), `reach_config` (a `ReachConfig` from a config
section), `summary` (the text a person reads) and `load_reach` (a run directory's result, for
figures). All of them take a composed Hydra config and a run directory, so tests call them
through `hydra.compose` and the scripts stay thin.

This module imports neither torch nor the heavy parts of certgym: for the built-in
environments every configuration error (an inverted or NaN box, unknown variable or env names,
the horizon, the image size, an unknown mode, a missing policy file) raises `AppError` before
torch is imported, and before anything is written.

A user's environment plugs in without editing certgym: a factory returning (scene, system,
env), called with `image_size=` (and `nuisance=`, `randomize=` when set):

    python verify/verify.py env=custom env.factory._target_=mypkg.make_env_parts \\
        'env.initial_box={pos:[-0.5,-0.4],vel:[0,0]}' policy.path=mine.zip
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import time
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from omegaconf import DictConfig, ListConfig, OmegaConf

from certgym.utils import guess_angles, limit_threads, stage

log = logging.getLogger("certgym.apps")

# conf/hydra/launcher/<name>.yaml share their names with the launcher plugins' schemas on
# purpose: `hydra/launcher=joblib` selects certgym's settings (n_jobs, Ray's options), which the
# plugin's schema validates. Hydra warns about that pairing in every process that composes a
# job's config (joblib's workers too, which import this module for the task function).
warnings.filterwarnings(
    "ignore", message=r"(?s).*validated against ConfigStore schema", category=UserWarning
)

# The built-in environments, torch-free (tests check these against certgym.scene.builtin,
# certgym.scene.scene.NUISANCE and certgym.envs): state names in Gymnasium's order, the angles
# shown in degrees, and the Gymnasium ids.
BUILTIN_STATE_NAMES = {
    "cartpole": ("x", "x_dot", "theta", "theta_dot"),
    "pendulum": ("theta", "theta_dot"),
    "acrobot": ("theta1", "theta2", "dtheta1", "dtheta2"),
}
BUILTIN_ANGLES = {"cartpole": ("theta",), "pendulum": ("theta",), "acrobot": ("theta1", "theta2")}
BUILTIN_GYM_IDS = {"cartpole": "CartPole-v1", "pendulum": "Pendulum-v1", "acrobot": "Acrobot-v1"}
NUISANCE_NAMES = ("camera_dx", "camera_dy", "camera_rot", "brightness", "contrast")


class AppError(Exception):
    """A configuration or input problem, reported in one line."""


class EnvParts(NamedTuple):
    """What the apps need of an environment: the `Scene` the policy sees, the
    `certgym.dynamics.System` (step function, state names, action kind) and the
    `EntityLayerObservation` that renders it (whose inner env the sampled check steps)."""

    scene: Any
    system: Any
    env: Any


def builtin_env_parts(
    name: str, image_size: int, nuisance: dict | None = None, randomize: bool = False
) -> EnvParts:
    """The parts of a built-in environment (`cartpole`, `pendulum`, `acrobot`)."""
    from certgym.dynamics import get_system
    from certgym.envs import make_env
    from certgym.scene.builtin import make_scene

    return EnvParts(
        make_scene(name, image_size, nuisance),
        get_system(name),
        make_env(name, image_size=image_size, nuisance=nuisance, randomize=randomize),
    )


# ---------------------------------------------------------------------------------- checks


def _abs(path: str) -> Path:
    """A path relative to where the app was started (Hydra changes nothing else)."""
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        from hydra.utils import to_absolute_path

        return Path(to_absolute_path(path))
    return Path(path).absolute()


def _int(value, name: str, least: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < least:
        raise AppError(f"{name} must be an integer >= {least}, got {value!r}")
    return value


def _plain(node):
    """A config node as plain Python (resolved), anything else unchanged."""
    if isinstance(node, (DictConfig, ListConfig)):
        return OmegaConf.to_container(node, resolve=True)
    return node


def _pair(v, where: str, finite: bool = True) -> tuple[float, float]:
    """[lo, hi] of two numbers (finite ones unless not `finite`; never NaN), or an AppError
    naming `where` and the value."""
    ok = isinstance(v, (list, tuple)) and len(v) == 2
    ok = ok and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
    if not ok:
        raise AppError(f"{where} must be [lo, hi] of two numbers, got {v!r}")
    lo, hi = float(v[0]), float(v[1])
    if math.isnan(lo) or math.isnan(hi) or (finite and (math.isinf(lo) or math.isinf(hi))):
        raise AppError(f"{where} must be {'finite' if finite else 'numbers, not NaN'}, got {v!r}")
    return lo, hi


def _properties_from(cfg_props, names) -> dict:
    props = _plain(cfg_props) if cfg_props else {}
    if not isinstance(props, dict):
        raise AppError(f"env.properties must map state variables to [lo, hi], got {props!r}")
    out = {}
    for n, v in props.items():
        if n not in names:
            raise AppError(
                f"env.properties.{n}: unknown state variable; variables are {list(names)}"
            )
        lo, hi = _pair(v, f"env.properties.{n}", finite=False)  # one-sided: [-inf, hi]
        if lo > hi:
            raise AppError(f"env.properties.{n} must be [lo, hi] with lo <= hi, got {v!r}")
        out[n] = (lo, hi)
    return out


def _box_from(cfg_box, names) -> np.ndarray:
    box = _plain(cfg_box)
    if not isinstance(box, dict):
        raise AppError(
            f"env.initial_box must map each state variable {list(names)} to [lo, hi], got {box!r}"
        )
    missing = [n for n in names if n not in box]
    unknown = [n for n in box if n not in names]
    if missing or unknown:
        raise AppError(f"env.initial_box needs {list(names)}: missing {missing}, unknown {unknown}")
    out = np.empty((len(names), 2))
    for k, n in enumerate(names):
        lo, hi = _pair(box[n], f"env.initial_box.{n}")
        if lo > hi:
            raise AppError(f"env.initial_box.{n} is inverted: lo={lo} > hi={hi}")
        out[k] = lo, hi
    return out


def _nuisance_from(cfg_nuisance) -> dict | None:
    nuisance = _plain(cfg_nuisance) if cfg_nuisance else None
    if not nuisance:
        return None
    if not isinstance(nuisance, dict):
        raise AppError(f"env.nuisance must map nuisance names to [lo, hi], got {nuisance!r}")
    out = {}
    for n, v in nuisance.items():
        if n not in NUISANCE_NAMES:
            raise AppError(
                f"env.nuisance.{n}: unknown nuisance; choose from {list(NUISANCE_NAMES)}"
            )
        lo, hi = _pair(v, f"env.nuisance.{n}")
        if lo > hi:
            raise AppError(f"env.nuisance.{n} is inverted: lo={lo} > hi={hi}")
        out[n] = (lo, hi)
    return out


def _builtin_name(env: Any) -> str:
    """'cartpole' for 'cartpole', 'CartPole-v1' or 'certgym/CartPole-v1' (torch-free)."""
    key = env.split("/")[-1] if isinstance(env, str) else env
    key = {v: k for k, v in BUILTIN_GYM_IDS.items()}.get(key, key)
    if key not in BUILTIN_STATE_NAMES:
        raise AppError(
            f"unknown environment {env!r}; built-in ones are {sorted(BUILTIN_STATE_NAMES)} "
            f"(or their Gymnasium ids); a user's env needs env.factory._target_=<its factory>"
        )
    return key


class EnvSpec(NamedTuple):
    """The environment a config names, found without importing torch."""

    name: str  # the built-in name, or the user env's label (env.name)
    builtin: bool
    image_size: int
    nuisance: dict | None
    factory: Any  # the env.factory node (None: built-in)
    state_names: tuple | None  # None for a user env until its factory has run
    angles: tuple | None  # shown in degrees (None: guessed from the names)


def env_spec(cfg: DictConfig) -> EnvSpec:
    """Check `env` and `image_size` of an app config (torch-free)."""
    size = _int(cfg.image_size, "image_size", 8)
    factory = cfg.env.get("factory")
    nuisance = _nuisance_from(cfg.env.get("nuisance"))
    angles = cfg.env.get("angles")
    if angles is not None:
        angles = _plain(angles)
        if isinstance(angles, str) or not all(isinstance(a, str) for a in angles):
            raise AppError(f"env.angles must be a list of state variable names, got {angles!r}")
        angles = tuple(angles)
    if factory is None:
        name = _builtin_name(cfg.env.name)
        names = BUILTIN_STATE_NAMES[name]
        return EnvSpec(name, True, size, nuisance, None, names, angles or BUILTIN_ANGLES[name])
    if isinstance(factory, DictConfig) and OmegaConf.is_missing(factory, "_target_"):
        raise AppError(
            "env.factory._target_ is not set: name your env's factory, e.g. "
            "env.factory._target_=mypkg.make_env_parts (returning scene, system, env)"
        )
    if not isinstance(factory, DictConfig) or not isinstance(factory.get("_target_"), str):
        raise AppError(
            "env.factory must name a Python factory, e.g. env.factory._target_=mypkg.make_parts "
            f"(returning scene, system, env); got {_plain(factory)!r}"
        )
    label = str(cfg.env.get("name") or factory._target_)
    return EnvSpec(label, False, size, nuisance, factory, None, angles)


def _as_parts(out, target: str, size: int) -> EnvParts:
    if isinstance(out, dict):
        out = tuple(out.get(k) for k in ("scene", "system", "env"))
    elif not isinstance(out, tuple) and all(hasattr(out, k) for k in ("scene", "system", "env")):
        out = (out.scene, out.system, out.env)
    if not isinstance(out, tuple) or len(out) != 3:
        raise AppError(
            f"env.factory {target} must return (scene, system, env), got {type(out).__name__}"
        )
    scene, system, env = out
    for what, obj, attr in (
        ("scene", scene, "state_names"),
        ("system", system, "step"),
        ("env", env, "observe"),
    ):
        if not hasattr(obj, attr):
            raise AppError(
                f"env.factory {target}: its {what} has no {attr!r} (got {type(obj).__name__}); "
                "return a certgym Scene, a certgym.dynamics.System and an EntityLayerObservation"
            )
    if tuple(scene.state_names) != tuple(system.state_names):
        raise AppError(
            f"env.factory {target}: the scene's state {tuple(scene.state_names)} differs from "
            f"the system's {tuple(system.state_names)}"
        )
    if scene.size != size:
        raise AppError(f"env.factory {target}: asked for {size} px, the scene is {scene.size} px")
    return EnvParts(scene, system, env)


def env_parts(spec: EnvSpec, randomize: bool = False) -> EnvParts:
    """The scene, system and env of `spec`: the built-in ones, or `env.factory`'s (imports
    torch)."""
    if spec.builtin:
        try:
            return builtin_env_parts(spec.name, spec.image_size, spec.nuisance, randomize)
        except (ValueError, TypeError) as err:
            raise AppError(str(err)) from err
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    kwargs: dict = {"image_size": spec.image_size}
    if spec.nuisance:
        kwargs["nuisance"] = spec.nuisance
    if randomize:
        kwargs["randomize"] = True
    target = spec.factory._target_
    try:
        out = instantiate(spec.factory, **kwargs)
    except InstantiationException as err:
        why = " ".join(line.strip() for line in str(err).splitlines() if line.strip())
        raise AppError(f"env.factory {target}: {why}") from err
    return _as_parts(out, target, spec.image_size)


def reach_config(section, where: str, **extra):
    """A `ReachConfig` from a config section (`verify`, `train.cert`): the keys ReachConfig
    knows (others are the app's own), then `extra`; a bad value is an AppError naming
    `<where>.<key>`. Torch-free."""
    from certgym.reach.config import ReachConfig

    values = _plain(section) if section is not None else {}
    if "alpha_crown" in values and "alpha" not in values:  # its earlier name
        values["alpha"] = values.pop("alpha_crown")
    kwargs = {k: v for k, v in values.items() if k in ReachConfig.keys()}
    kwargs.update(extra)
    try:
        return ReachConfig(**kwargs)
    except (TypeError, ValueError) as err:
        raise AppError(str(err).replace("ReachConfig: ", f"{where}.")) from err


def auto_threads() -> int | None:
    """The thread count a launcher gives a job: $OMP_NUM_THREADS (joblib's loky workers set it
    to cores // n_jobs, Ray's workers to the task's num_cpus), else the submitit launchers'
    `cpus_per_task`; None when neither says."""
    v = os.environ.get("OMP_NUM_THREADS", "")
    if v.isdigit() and int(v) >= 1:
        return int(v)
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        c = HydraConfig.get().launcher.get("cpus_per_task")
        if isinstance(c, int) and not isinstance(c, bool) and c >= 1:
            return c
    return None


def check_threads(cfg) -> int | None:
    """`threads`: torch (and OpenMP/BLAS) threads for this job: an integer, `auto` (what the
    launcher gives the job, see `auto_threads`) or null (torch's default). Torch-free."""
    n = cfg.get("threads", "auto")
    if n is None:
        return None
    if n == "auto":
        return auto_threads()
    return _int(n, "threads")


def _threads(cfg) -> int | None:
    """Apply `threads` (see `check_threads`) before torch does any work."""
    return limit_threads(check_threads(cfg))


def _policy_path(cfg) -> Path:
    if cfg.policy.get("path") is None:
        raise AppError("policy.path is not set")
    return _abs(str(cfg.policy.path))


def _missing_policy(path: Path) -> AppError:
    shipped = sorted(p.name for p in path.parent.glob("*.zip")) if path.parent.exists() else []
    hint = f"; shipped policies in {path.parent}: {shipped}" if shipped else ""
    return AppError(f"policy file not found: {path}{hint}")


def _load_policy(path: Path, expected_shape, env_name: str, size: int):
    from stable_baselines3 import PPO

    if not path.exists():
        raise _missing_policy(path)
    try:
        model = PPO.load(path, device="cpu")
    except Exception as err:  # noqa: BLE001 (any load failure is the user's file)
        raise AppError(f"cannot load {path} as a Stable-Baselines3 PPO model: {err}") from err
    got = tuple(model.observation_space.shape)
    if got != tuple(expected_shape):
        raise AppError(
            f"policy {path} takes observations of shape {got}, but {env_name} at {size} px gives "
            f"{tuple(expected_shape)}; was it trained at another image size?"
        )
    return model


class VerifyJob(NamedTuple):
    """A checked verify configuration (everything torch-free that can be checked)."""

    spec: EnvSpec
    horizon: int
    box: np.ndarray | None  # None for a user env until its factory has run
    properties: dict | None
    reach: Any  # ReachConfig
    policy: Path | None  # None: an untrained stand-in is made (benchmarks only)


def check_verify(cfg: DictConfig, need_policy: bool = True) -> VerifyJob:
    """Every check of a verify config that needs no torch, in the order a person reads the
    config: env, image size, horizon, box, properties, verifier options, policy file."""
    spec = env_spec(cfg)
    horizon = _int(cfg.horizon, "horizon")
    box = props = None
    if OmegaConf.is_missing(cfg.env, "initial_box"):
        raise AppError("env.initial_box is not set: give each state variable's [lo, hi]")
    if spec.state_names is not None:
        box = _box_from(cfg.env.initial_box, spec.state_names)
        props = _properties_from(cfg.env.get("properties"), spec.state_names)
    rcfg = reach_config(cfg.verify, "verify")
    check_threads(cfg)
    path = _policy_path(cfg)
    if not path.exists():
        if need_policy:
            raise _missing_policy(path)
        path = None
    return VerifyJob(spec, horizon, box, props, rcfg, path)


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
    box = np.asarray(result.boxes)[t, k] if t is not None else None
    where = f" ({_interval(box[0], box[1], angle)})" if box is not None else ""
    return (
        f"{head}: unknown: the reachable box left it at step {t}{where}, and none of the "
        f"{result.n_samples} sampled trajectories did; the bound may be loose (try more "
        "verify.max_cells, verify.split_depth or verify.partitions) or the property may fail "
        "from states the samples missed"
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
    except AppError as err:
        print(f"error: {err}", file=sys.stderr)
        if not in_multirun():
            sys.exit(2)
        write_job_record(
            run_dir,
            {
                "app": app,
                "status": "error",
                "error": str(err),
                "started": started,
                "finished": time.time(),
            },
        )
        return None


# ------------------------------------------------------------------------------------ verify


def verify(cfg: DictConfig, run_dir: Path, job: VerifyJob | None = None, model=None):
    """Reachability of the configured policy; writes reach.json, reach.png, samples.npz and
    verify.log in `run_dir` and returns the ReachResult. (`job` and `model`: already checked
    or loaded by a caller, e.g. the benchmark app.)"""
    started = time.time()
    # CHECKS (torch-free for built-in envs; nothing is written until they all pass)
    job = job or check_verify(cfg)
    _threads(cfg)
    spec = job.spec
    prog = job.reach.progress

    # LOAD
    with stage(f"loading {spec.name} at {spec.image_size} px", enabled=prog):
        from certgym.reach import reach

        parts = env_parts(spec)
    box, props = job.box, job.properties
    names = tuple(parts.scene.state_names)
    if box is None:  # a user's env: its state names are known now (still before any bound)
        box = _box_from(cfg.env.initial_box, names)
        props = _properties_from(cfg.env.get("properties"), names)
    if model is None:
        with stage(f"loading policy {job.policy}", enabled=prog):
            model = _load_policy(
                job.policy, parts.env.observation_space.shape, spec.name, spec.image_size
            )

    # RUN
    try:
        result = reach(
            model,
            parts.scene,
            job.horizon,
            box,
            config=job.reach,
            properties=props,
            system=parts.system,
            env=parts.env,
            policy_path=str(job.policy) if job.policy else None,
        )
    except ValueError as err:
        raise AppError(str(err)) from err

    # OUTPUT
    angles = spec.angles if spec.angles is not None else guess_angles(names)
    run_dir.mkdir(parents=True, exist_ok=True)
    record = result.to_json()
    record["reach_config"] = record.pop("config")  # the ReachConfig used
    record["config"] = OmegaConf.to_container(cfg, resolve=True)  # the whole app config
    record["angles"] = list(angles)
    _write_atomic(
        run_dir / "reach.json", lambda p: p.write_text(json.dumps(record, indent=2) + "\n")
    )

    def savez(p):
        with open(p, "wb") as f:
            np.savez_compressed(f, samples=result.samples)

    _write_atomic(run_dir / "samples.npz", savez)
    with stage("drawing reach.png", enabled=prog):
        from certgym.plotting import reach_figure, save_figure

        fig = reach_figure(result, angles=angles)
        save_figure(fig, run_dir / "reach.png")
    logname = _log_name("verify.log")
    text = summary(result, angles)
    written = ", ".join(
        str(run_dir / f) for f in ("reach.json", "reach.png", "samples.npz", logname)
    )
    _emit(text + f"\nwrote {written}", run_dir, logname)
    write_job_record(
        run_dir,
        {
            "app": "verify",
            "status": "ok",
            **_verify_row(result, angles),
            "started": started,
            "finished": time.time(),
        },
    )
    return result


def _verify_row(result, angles) -> dict:
    """The summary-table row of one verification."""
    b = np.asarray(result.boxes)[-1]
    row = {
        "env": result.env,
        "px": result.image_size,
        "T": result.horizon_done,
        "mode": result.mode,
        "cells": (result.cells_per_step or [None])[-1],
        "escapes": f"{result.escapes}/{result.n_samples}",
    }
    for p in result.properties:
        s = p["status"]
        row[f"prop {p['variable']}"] = s + (f"@{p['lost_at']}" if s == "unknown" else "")
    for k, n in enumerate(result.state_names):
        w = float(b[k, 1] - b[k, 0])
        row[f"width {n}"] = f"{math.degrees(w):.3g}°" if n in angles else f"{w:.4g}"
    row["s/step"] = round(float(result.timings_s.get("per_step", 0.0)), 4)
    return row


def load_reach(run_dir) -> Any:
    """A verify run's result from its directory (reach.json and samples.npz), with the
    attributes the figures read (state_names, boxes, cell_boxes, samples, ...)."""
    from types import SimpleNamespace

    run_dir = Path(run_dir)
    rec = json.loads((run_dir / "reach.json").read_text())
    ns = SimpleNamespace(**rec)
    ns.state_names = tuple(rec["state_names"])
    ns.boxes = np.asarray(rec["boxes"], dtype=float)
    ns.initial_box = np.asarray(rec["initial_box"], dtype=float)
    ns.cell_boxes = [
        np.asarray(c, dtype=float).reshape(-1, len(ns.state_names), 2) for c in rec["cell_boxes"]
    ]
    ns.samples = np.load(run_dir / "samples.npz")["samples"]
    return ns


# ------------------------------------------------------------------------------------- train


def train(cfg: DictConfig, run_dir: Path) -> dict:
    """PPO on the configured pixel environment; writes model.zip and train.json in `run_dir`
    (and a shipped copy at `train.out`). Returns the train.json record."""
    started = time.time()
    # CONFIG (torch-free checks first)
    spec = env_spec(cfg)
    size = spec.image_size
    ppo = _plain(cfg.env.ppo)
    n_envs = int(ppo.pop("n_envs"))
    # rewards scaled by a running estimate of the return's spread (SB3's VecNormalize on the
    # rewards only): training's business, the actor (and so what is verified) is unchanged
    norm_reward = bool(ppo.pop("norm_reward", False))
    total = _int(cfg.train.total_timesteps, "train.total_timesteps")
    cert = cfg.train.get("cert")
    cert_every = _int(cert.every, "train.cert.every", 0) if cert else 0
    if cert_every:
        cert_horizon = _int(cert.horizon, "train.cert.horizon")
        cert_samples = _int(cert.n_samples, "train.cert.n_samples")
    randomize = bool(cfg.train.randomize)
    if randomize and not spec.nuisance:
        raise AppError("train.randomize=true needs a nuisance box (env.nuisance)")
    pixel_scale = cfg.policy.get("pixel_scale")
    if pixel_scale is not None and (
        isinstance(pixel_scale, bool)
        or not isinstance(pixel_scale, (int, float))
        or not (math.isfinite(pixel_scale) and pixel_scale > 0)
    ):
        raise AppError(f"policy.pixel_scale must be a positive number, got {pixel_scale!r}")

    def cert_checks(names):
        box = _box_from(cfg.env.initial_box, names)
        box = {n: tuple(b) for n, b in zip(names, box.tolist(), strict=True)}
        return box, _properties_from(cfg.env.get("properties"), names)

    if cert_every and spec.state_names is not None:
        cert_box, cert_props = cert_checks(spec.state_names)
    max_steps = cfg.env.get("max_episode_steps")
    if max_steps is not None:
        max_steps = _int(max_steps, "env.max_episode_steps")
    _threads(cfg)

    # SET-UP
    import gymnasium as gym
    from gymnasium.wrappers import TimeLimit
    from stable_baselines3 import PPO
    from stable_baselines3.common.monitor import Monitor

    from certgym.callbacks import CertCallback, ProgressCallback
    from certgym.policy import policy_kwargs, ship_model
    from certgym.policy.sb3 import centering
    from certgym.vec_env import BatchedVecEnv, make_vec_env
    from certgym.wrappers import ResetOptions

    if spec.builtin and max_steps is None:
        from certgym.envs import MAX_STEPS

        max_steps = MAX_STEPS[spec.name]
    first = env_parts(spec)  # the verified parts; the factory is checked before training
    if cert_every and spec.state_names is None:
        cert_box, cert_props = cert_checks(tuple(first.scene.state_names))
    reset_options = _plain(cfg.env.get("reset_options")) or None

    def with_options(env):
        return ResetOptions(env, reset_options) if reset_options else env

    def limited(env):
        return TimeLimit(env, max_steps) if max_steps else env

    # Monitor(TimeLimit(ResetOptions(wrapper))) per env, all rendered in one batched call.
    if spec.builtin:
        venv = make_vec_env(
            spec.name,
            n_envs,
            image_size=size,
            seed=int(cfg.seed),
            nuisance=spec.nuisance,
            randomize=randomize,
            reset_options=reset_options,
            max_episode_steps=max_steps,
        )
    else:

        def factory(rank):
            def make():
                env = with_options(env_parts(spec, randomize=randomize).env)
                env.reset(seed=int(cfg.seed) + rank)
                return Monitor(limited(env))

            return make

        venv = BatchedVecEnv([factory(i) for i in range(n_envs)])
    if norm_reward:
        from stable_baselines3.common.vec_env import VecNormalize

        venv = VecNormalize(venv, norm_obs=False, norm_reward=True, gamma=ppo.get("gamma", 0.99))
    ppo["batch_size"] = min(int(ppo.get("batch_size", 64)), n_envs * int(ppo.get("n_steps", 2048)))
    try:
        center = centering(first.env, None if pixel_scale is None else float(pixel_scale))
        activation = cfg.policy.activation or cfg.env.get("activation")
        kwargs = policy_kwargs(cfg.policy.preset, activation, center=center)
    except ValueError as err:
        raise AppError(str(err)) from err
    callbacks = [ProgressCallback(total, every=max(total // 20, 1))]
    if cert_every:
        # a built-in env by name; a user's as its (scene, system, env)
        where = (
            dict(env=spec.name, image_size=size)
            if spec.builtin
            else dict(env=first.env, scene=first.scene, system=first.system)
        )
        cert_cfg = reach_config(cert, "train.cert", n_samples=cert_samples, progress=False)
        try:
            callbacks.append(
                CertCallback(
                    **where,
                    initial_box=cert_box,
                    horizon=cert_horizon,
                    every=cert_every,
                    config=cert_cfg,
                    properties=cert_props,
                    nuisance=spec.nuisance if spec.builtin else None,
                    budget_s=cert.get("budget_s"),
                    background=bool(cert.get("background", False)),
                    verbose=1,
                )
            )
        except (ValueError, TypeError) as err:
            raise AppError(f"train.cert: {err}") from err
    run_dir.mkdir(parents=True, exist_ok=True)
    model = PPO(
        "MlpPolicy",
        venv,
        seed=int(cfg.seed),
        device=cfg.device,
        verbose=0,
        policy_kwargs=kwargs,
        tensorboard_log=str(run_dir / "tb") if cfg.train.tensorboard else None,
        **ppo,
    )
    print(
        f"training {spec.name} at {size} px for {total} steps ({cfg.policy.preset} actor)",
        file=sys.stderr,
    )

    # LOOP
    model.learn(total_timesteps=total, callback=callbacks)

    # LOGGING
    env = limited(with_options(env_parts(spec).env))
    if not isinstance(env, gym.Env):  # pragma: no cover (the factory's env is checked above)
        raise AppError("env.factory: the env is not a gymnasium.Env")
    returns = []
    for k in range(int(cfg.train.eval_episodes)):
        obs, _ = env.reset(seed=int(cfg.seed) + 1000 + k)
        done, ret = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, r, term, trunc, _ = env.step(action)
            ret += float(r)
            done = term or trunc
        returns.append(ret)
    report = {
        "env": spec.name,
        "image_size": size,
        "timesteps": total,
        "preset": cfg.policy.preset,
        "activation": kwargs["activation_fn"].__name__,
        "pixel_scale": float(kwargs["features_extractor_kwargs"]["scale"][0]),
        "eval_return_mean": float(np.mean(returns)) if returns else None,
        "eval_return_std": float(np.std(returns)) if returns else None,
        "eval_episodes": len(returns),
        "reset_options": reset_options,
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    if len(callbacks) > 1:
        report["cert"] = callbacks[1].results
    model.save(run_dir / "model.zip")
    (run_dir / "train.json").write_text(json.dumps(report, indent=2) + "\n")
    if cfg.train.out:
        out = _abs(str(cfg.train.out))
        out.parent.mkdir(parents=True, exist_ok=True)
        ship_model(model, out)
        out.with_suffix(".json").write_text(json.dumps(report, indent=2) + "\n")
        print(f"shipped {out}", file=sys.stderr)
    if returns:
        print(
            f"{spec.name} {size}px: mean return {report['eval_return_mean']:.1f} +- "
            f"{report['eval_return_std']:.1f} over {len(returns)} episodes"
        )
    row = {"env": spec.name, "px": size, "steps": total, "return": report["eval_return_mean"]}
    write_job_record(
        run_dir,
        {"app": "train", "status": "ok", **row, "started": started, "finished": time.time()},
    )
    return report
