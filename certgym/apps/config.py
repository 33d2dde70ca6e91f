"""The apps' configuration, checked before torch is imported: the built-in environments' names,
`AppError`, `EnvParts` and `env_parts` (the scene, system and wrapped env of a built-in
environment, or of a user's through `env.factory`), the checks of boxes, properties, nuisance,
sizes and threads, `reach_config` (a `ReachConfig` from a config section), `check_verify`
(a verify job, every input checked) and `check_launcher` (the launcher plugin a command line
asks for)."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from omegaconf import DictConfig, ListConfig, OmegaConf

from certgym.options import IMAGE_SIZE_MAX, IMAGE_SIZE_MIN
from certgym.utils import limit_threads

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


def _flag(value, name: str) -> bool:
    """true or false, or an AppError naming `name` and the value (`bool("no")` is True)."""
    if not isinstance(value, bool):
        raise AppError(f"{name} must be true or false, got {value!r}")
    return value


def _positive(value, name: str) -> float:
    """A finite number > 0, or an AppError naming `name` and the value."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not ok or not math.isfinite(value) or value <= 0:
        raise AppError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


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
    size = _int(cfg.image_size, "image_size", IMAGE_SIZE_MIN)
    if size > IMAGE_SIZE_MAX:
        raise AppError(f"image_size must be an integer <= {IMAGE_SIZE_MAX}, got {size!r}")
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


def reach_config(section, where: str, own: tuple = (), **extra):
    """A `ReachConfig` from a config section (`verify`, `train.cert`): the keys ReachConfig
    knows, then `extra`; `own` names the section's keys that are the app's (`train.cert.every`).
    A bad value, or a key that is neither, is an AppError naming `<where>.<key>`. Torch-free."""
    from certgym.reach.config import ReachConfig

    values = _plain(section) if section is not None else {}
    if "alpha_crown" in values:  # its earlier name; every preset sets `alpha`, so it must win
        values["alpha"] = values.pop("alpha_crown")
    known = ReachConfig.keys()
    unknown = [k for k in values if k not in known and k not in own]
    if unknown:
        # a misspelt option (+verify.max_cell=64) would otherwise run with the preset's value
        raise AppError(
            f"{where}.{unknown[0]}: unknown option (value {values[unknown[0]]!r}); the options "
            f"are {sorted(known + tuple(own))}"
        )
    kwargs = {k: v for k, v in values.items() if k in known}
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


# hydra/launcher=<name> (conf/hydra/launcher/): the plugin package each needs, and its extra
LAUNCHER_PLUGINS = {
    "joblib": ("hydra_plugins.hydra_joblib_launcher", "hydra-joblib-launcher", "joblib"),
    "ray": ("hydra_plugins.hydra_ray_launcher", "hydra-ray-launcher", "ray"),
    "submitit_local": ("hydra_plugins.hydra_submitit_launcher", "hydra-submitit-launcher", "slurm"),
    "submitit_slurm": ("hydra_plugins.hydra_submitit_launcher", "hydra-submitit-launcher", "slurm"),
}


def check_launcher(argv: list[str] | None = None) -> None:
    """Stop with one line, `error: ...` (exit status 2), when a multirun command line (default
    sys.argv) picks a launcher of conf/hydra/launcher/ whose Hydra plugin is not installed:
    Hydra would fail with a traceback ("Unknown plugin class") before any app code runs. A
    single run, and Hydra's `--cfg`, `--help`, `--info` and shell completion, never start the
    launcher, so they pass. The apps' scripts call it before Hydra starts. Torch-free."""
    import importlib.util
    import sys

    args = sys.argv[1:] if argv is None else list(argv)
    looks = {"-c", "--cfg", "-h", "--help", "--hydra-help", "-i", "--info"}
    looks |= {"-sc", "--shell-completion"}
    if any(a.split("=")[0] in looks for a in args):
        return
    if not any(a in ("-m", "--multirun") or a.lstrip("+") == "hydra.mode=MULTIRUN" for a in args):
        return
    for arg in args:
        key, _, name = arg.lstrip("+~").partition("=")
        name = name.strip("'\"")  # (Hydra's quoted values)
        if key.split("@")[0] != "hydra/launcher" or name not in LAUNCHER_PLUGINS:
            continue
        module, package, extra = LAUNCHER_PLUGINS[name]
        try:
            found = importlib.util.find_spec(module) is not None
        except ImportError:  # (hydra_plugins itself missing)
            found = False
        if not found:
            print(
                f"error: hydra/launcher={name} needs Hydra's {package} plugin, which is not "
                f'installed: pip install -e ".[{extra}]"',
                file=sys.stderr,
            )
            raise SystemExit(2)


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
