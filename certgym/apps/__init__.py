"""The work behind the Hydra apps `verify/verify.py`, `train/train.py` and `verify/benchmark.py`.

Holds `verify` (load a shipped or given SB3 policy, check it fits the environment, run the
reachability analysis and write reach.json, reach.png, samples.npz and verify.log), `train`
(PPO on a pixel environment, with the checks a user needs), `EnvParts` and `env_parts` (the
scene, system and wrapped env of a built-in environment, or of a user's through the config
entry `env.factory`, a Hydra `_target_`), `reach_config` (a `ReachConfig` from a config
section), `summary` (the text a person reads), `load_reach` (a run directory's result, for
figures) and `check_launcher` (a launcher plugin the command line asks for, checked before
Hydra starts). All of them take a composed Hydra config and a run directory, so tests call them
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

import warnings

from certgym.apps.config import (
    BUILTIN_ANGLES,
    BUILTIN_GYM_IDS,
    BUILTIN_STATE_NAMES,
    NUISANCE_NAMES,
    AppError,
    EnvParts,
    EnvSpec,
    VerifyJob,
    builtin_env_parts,
    check_launcher,
    check_verify,
    env_parts,
    env_spec,
    reach_config,
)
from certgym.apps.output import run_app, summary, write_job_record
from certgym.apps.run import load_reach, train, verify

# conf/hydra/launcher/<name>.yaml share their names with the launcher plugins' schemas on
# purpose: `hydra/launcher=joblib` selects certgym's settings (n_jobs, Ray's options), which the
# plugin's schema validates. Hydra warns about that pairing in every process that composes a
# job's config (joblib's workers too, which import this module for the task function).
warnings.filterwarnings(
    "ignore", message=r"(?s).*validated against ConfigStore schema", category=UserWarning
)


__all__ = [
    "BUILTIN_ANGLES",
    "BUILTIN_GYM_IDS",
    "BUILTIN_STATE_NAMES",
    "NUISANCE_NAMES",
    "AppError",
    "EnvParts",
    "EnvSpec",
    "VerifyJob",
    "builtin_env_parts",
    "check_launcher",
    "check_verify",
    "env_parts",
    "env_spec",
    "load_reach",
    "reach_config",
    "run_app",
    "summary",
    "train",
    "verify",
    "write_job_record",
]
