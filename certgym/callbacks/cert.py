"""`CertCallback`: verification during training, logged as `cert/...`; and `CertError`.

Where results are logged: every verification run is written as one record at the
`num_timesteps` its policy was taken at (its snapshot), straight to the output formats of the
model's SB3 logger: TensorBoard gets it at that `global_step`, CSV and JSON as a row of its own
carrying `cert/timesteps`. A background run comes back thousands of steps after its snapshot;
`logger.record` would put it at the step of the next dump, and a `logger.dump(step)` of our own
would carry training's pending values to the wrong step with it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import multiprocessing as mp
import numbers
import pickle
import sys
import warnings
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import DISABLED, Image, KVWriter, TensorBoardOutputFormat

from certgym.callbacks.run import Job, builtin_parts, certify, failure, one_line, snapshot
from certgym.callbacks.worker import WORKER_NICE, Worker
from certgym.reach import ReachConfig
from certgym.scene.builtin import STATE_NAMES, canonical_name
from certgym.scene.scene import NUISANCE, Scene, check_size

VERDICTS = {"verified": 1, "unknown": 0, "violated": -1}
_NOT_TEXT = ("stdout", "log")  # per-step series and error strings: not in the printed table
_IMAGE = ("stdout", "log", "json", "csv")  # images go to TensorBoard only


class CertError(RuntimeError):
    """A verification run failed in the background process (raised with `raise_errors=True`;
    the message carries the worker's traceback)."""


class CertCallback(BaseCallback):
    """Verify the policy every `every` environment steps during training, and log `cert/...`.

    The environment is either built in (`CertCallback("pendulum", 25, box)`) or your own: its
    `Scene`, `certgym.dynamics.System` and `EntityLayerObservation` wrapper
    (`CertCallback(scene=..., system=..., env=..., initial_box=...)`; `scene` defaults to the
    wrapper's). The wrapper is used for the sampled check only; a private copy of its inner
    environment is stepped, so it may be one that training uses.

    A run that raises is logged (`cert/failed` = 1, its one-line summary to the logger's text
    output and, when `verbose >= 1`, to stderr) and kept in `results`, and training continues.
    The README lists every logged key; every run is also kept in `results` as a dict, and the
    latest successful run's `ReachResult` in `last_result`.

    Args:
        env: a built-in environment name ("pendulum", "cartpole", "acrobot" or a Gymnasium id),
            or your own `EntityLayerObservation` (with `system`).
        image_size: the observation size the policy trains on (built-in environments).
        initial_box: {state variable: (lo, hi)}, or (n_x, 2) in the scene's state order.
        horizon: T.
        every: interval in environment steps (the first run happens after `every` steps).
        config: the `ReachConfig` (by default a light one, as conf/verify/split.yaml and the
            train app's `train.cert`: symbolic cells, 16 of them, 3 cuts per step, no
            finer-grid try (`fine_cells=0`); 200 samples, no progress bars).
        properties, nuisance: as in `certgym.reach.reach`.
        figure: log the reachable-set figure `cert/reach` (TensorBoard).
        verbose: 1 prints a line per run (and per skipped or failed run) to stderr.
        scene, system: your own environment's scene and dynamics.
        budget_s: seconds a run may take: it stops at the first step boundary past it and
            reports the steps it completed (`cert/horizon_done`); passed to
            `ReachConfig(budget_s=...)`. None: no budget (or the config's).
        background: verify in a separate process, on a snapshot of the actor's weights taken
            when the run is due; training does not wait. At most one run is in flight: a run
            due while one is in flight is skipped and counted (`cert/skipped`). Results are
            logged at the snapshot's `num_timesteps` when they come back; the one in flight
            at the end of training is waited for. The worker runs one torch thread, at a
            lower priority (`worker_nice`).
        raise_errors: let a failing run raise (for debugging); a background run's failure
            raises `CertError` with its traceback.
        start_method: how the background process starts: "fork" (the default where the
            platform has it: the worker inherits the scene, its pose maps and the system as
            they are) or "spawn"/"forkserver" (the job is pickled: built-in environments are
            rebuilt in the worker; your own need picklable pose maps and step function).
        worker_nice: how much lower the worker's scheduling priority is (`os.nice`): on a
            machine whose cores are all busy, training keeps its share and the worker's runs
            take longer (and more due runs are skipped); 0 gives it training's priority.

    Example:
        >>> cb = CertCallback("pendulum", 25, {"theta": (0.70, 0.79), "theta_dot": (0, 0)},
        ...                   horizon=3, every=20_000, budget_s=30.0, background=True)
        >>> cb.config.budget_s, cb.in_flight
        (30.0, None)
    """

    def __init__(
        self,
        env=None,
        image_size: int | None = None,
        initial_box=None,
        horizon: int = 5,
        every: int = 10_000,
        config: ReachConfig | None = None,
        properties: dict | None = None,
        nuisance: dict | None = None,
        figure: bool = True,
        verbose: int = 0,
        *,
        scene: Scene | None = None,
        system=None,
        budget_s: float | None = None,
        background: bool = False,
        raise_errors: bool = False,
        start_method: str | None = None,
        worker_nice: int = WORKER_NICE,
    ):
        super().__init__(verbose)
        count = _whole(every)
        if count is None or count < 1:
            raise ValueError(
                f"CertCallback: every must be a positive number of steps, got {every!r}"
            )
        every = count
        steps = _whole(horizon)
        if steps is None:
            raise ValueError(f"CertCallback: horizon must be an integer, got {horizon!r}")
        horizon = steps
        if horizon < 1:
            raise ValueError(f"CertCallback: horizon must be >= 1, got {horizon}")
        for flag, value in (
            ("figure", figure),
            ("background", background),
            ("raise_errors", raise_errors),
        ):
            if not isinstance(value, bool):
                raise TypeError(f"CertCallback: {flag} must be True or False, got {value!r}")
        nuisance = _check_nuisance(nuisance)

        # THE ENVIRONMENT: a built-in name, or scene + system + wrapper
        self.env_name: str | None = None
        self.scene = self.system = self.env = None
        if isinstance(env, str):
            if scene is not None or system is not None:
                raise ValueError(
                    f"CertCallback: env={env!r} names a built-in environment; scene= and "
                    "system= are for your own one, with env=EntityLayerObservation(...)"
                )
            self.env_name = canonical_name(env)
            if image_size is None:
                raise ValueError(
                    f"CertCallback: the built-in {self.env_name!r} needs image_size (the "
                    "observation size the policy trains on)"
                )
            image_size = check_size(image_size, "CertCallback")
            names = STATE_NAMES[self.env_name]
        else:
            self.scene, self.system, self.env = _check_custom(env, scene, system, image_size)
            if nuisance is not None:
                self.scene = self.scene.with_nuisance(nuisance)
            image_size = self.scene.size
            names = self.scene.state_names
        self.image_size, self.horizon, self.every = image_size, horizon, every
        self.initial_box = _check_box(initial_box, names)
        self.properties = _check_properties(properties, names)
        self.nuisance = nuisance

        # THE RUN
        if config is None:  # light enough to run during training (conf/verify/split.yaml)
            # every key split.yaml sets, mode too: ReachConfig's own default mode is tight
            config = ReachConfig(
                mode="symbolic",
                max_cells=16,
                split_depth=3,
                fine_cells=0,
                n_samples=200,
                progress=False,
            )
        if not isinstance(config, ReachConfig):
            raise TypeError(
                f"CertCallback: config must be a ReachConfig, got {type(config).__name__}"
            )
        if budget_s is not None:
            ok = isinstance(budget_s, numbers.Real) and not isinstance(budget_s, (bool, np.bool_))
            if not ok or not math.isfinite(budget_s) or budget_s <= 0:
                raise ValueError(
                    "CertCallback: budget_s must be a positive number of seconds (or None), got "
                    f"{budget_s!r}"
                )
            config = dataclasses.replace(config, budget_s=float(budget_s))
        if background and config.progress:  # the worker's bars would cut through training's
            config = dataclasses.replace(config, progress=False)
        self.config = config
        methods = mp.get_all_start_methods()
        if start_method is None:
            start_method = "fork" if "fork" in methods else "spawn"
        if start_method not in methods:
            raise ValueError(
                f"CertCallback: start_method must be one of {methods}, got {start_method!r}"
            )
        self.figure, self.background, self.raise_errors = figure, background, raise_errors
        self.start_method = start_method
        nice = _whole(worker_nice)
        if nice is None or nice < 0:
            raise ValueError(
                f"CertCallback: worker_nice must be an integer >= 0, got {worker_nice!r}"
            )
        self.worker_nice = nice
        self.results: list[dict] = []
        self.last_result = None  # the latest successful run's ReachResult
        self.skipped = 0
        self._next = every
        self._job: Job | None = None
        self._worker: Worker | None = None

    # ------------------------------------------------------------------ the SB3 template
    def _init_callback(self) -> None:
        if self.env_name is not None:  # built once per learn(): scene, System and a private env
            parts = builtin_parts(self.env_name, self.image_size, self.nuisance)
            self.scene, self.system, self.env = parts["scene"], parts["system"], parts["env"]
        action = _check_model(self.model, self.system, self.env)
        self._job = Job(
            scene=self.scene,
            system=self.system,
            env=self.env,
            horizon=self.horizon,
            initial_box=self.initial_box,
            config=self.config,
            properties=self.properties,
            action=action,
            figure=self.figure,
            builtin=None
            if self.env_name is None
            else (self.env_name, self.image_size, self.nuisance),
        )
        self._next = (self.num_timesteps // self.every + 1) * self.every
        self._scalar_layout()
        if self.background:
            self._start_worker()

    def _on_step(self) -> bool:
        try:
            if self._worker is not None and self._worker.in_flight is not None:
                rec = self._worker.poll()
                if rec is not None:
                    self._done(rec)
            if self.num_timesteps >= self._next:
                self._next = (self.num_timesteps // self.every + 1) * self.every
                self._due()
        except BaseException:  # KeyboardInterrupt, or raise_errors: nothing stays behind
            self.close()
            raise
        return True

    def _on_training_end(self) -> None:
        try:
            self.wait()
        finally:
            self.close()

    # ------------------------------------------------------------------ public
    @property
    def in_flight(self) -> int | None:
        """The snapshot `num_timesteps` of the background run in flight, or None."""
        return None if self._worker is None else self._worker.in_flight

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the background run in flight (if any) is back, and log it; False if
        `timeout` seconds passed first."""
        if self._worker is None or self._worker.in_flight is None:
            return True
        rec = self._worker.poll(timeout)
        if rec is None:
            return False
        self._done(rec)
        return True

    def close(self) -> None:
        """Stop the background worker now (a run in flight is abandoned). The end of training
        does this; so does an exception out of this callback, and the interpreter's exit.
        Call it after catching an exception out of `learn()` in a process that goes on."""
        if self._worker is not None:
            self._worker.close()
            self._worker = None

    # ------------------------------------------------------------------ runs
    def _due(self) -> None:
        t = self.num_timesteps
        if not self.background:
            rec = certify(self._job, self.model, t, raise_errors=self.raise_errors)
            rec["skipped"] = self.skipped
            self._done(rec)
            return
        if self._worker is not None and self._worker.in_flight is not None:
            self.skipped += 1
            self._write(t, {"cert/skipped": self.skipped})
            if self.verbose >= 1:
                print(
                    f"cert at {t}: skipped (the run of {self._worker.in_flight} steps is still "
                    f"in flight; {self.skipped} skipped so far)",
                    file=sys.stderr,
                )
            return
        try:
            if self._worker is None or not self._worker.alive:  # closed, or it died: another
                self._start_worker()
            actor = snapshot(self.model)
            self._worker.submit(t, actor, self.skipped)
        except Exception as err:
            if self.raise_errors:
                raise
            rec = failure(t, err, 0.0)
            rec["skipped"] = self.skipped
            self._done(rec)

    def _done(self, rec: dict) -> None:
        """Keep and log a finished run's record (at its snapshot's step)."""
        rec["logged_at"] = self.num_timesteps
        images = rec.pop("images", {})
        result = rec.pop("result", None)
        if result is not None:
            self.last_result = result
        self.results.append(rec)
        self._log(rec, images)
        if rec["failed"] and self.raise_errors:
            raise CertError(
                f"CertCallback: the verification of the policy at {rec['timesteps']} steps "
                f"failed: {rec['error']}\n{rec.get('traceback', '')}"
            )

    def _start_worker(self) -> None:
        self.close()
        job = self._job
        if self.start_method != "fork":
            job = job.portable()
            try:
                pickle.dumps(job)
            except Exception as err:
                raise TypeError(
                    f"CertCallback: start_method={self.start_method!r} pickles the scene, "
                    f"system and env, and these cannot be pickled ({one_line(err)}); use "
                    "start_method='fork', or pose maps and a step function defined at module "
                    "level"
                ) from None
        self._worker = Worker(job, self.start_method, self.worker_nice)

    # ------------------------------------------------------------------ logging
    def _log(self, rec: dict, images: dict) -> None:
        t = rec["timesteps"]
        lag = "" if rec["logged_at"] == t else f", logged at {rec['logged_at']}"
        v: dict[str, Any] = {
            "cert/timesteps": t,
            "cert/failed": int(rec["failed"]),
            "cert/seconds": rec["seconds"],
            "cert/skipped": rec.get("skipped", self.skipped),
        }
        ex: dict[str, tuple] = {}
        if rec["failed"]:
            v["cert/error"] = rec["error"]
            ex["cert/error"] = _NOT_TEXT
            line = f"cert at {t} steps: failed: {rec['error']}"
            self.logger.log(line)
            if self.verbose >= 1:
                print(line + lag, file=sys.stderr)
            self._write(t, v, ex)
            return
        v["cert/escapes"] = rec["escapes"]
        v["cert/horizon_done"] = rec["horizon_done"]
        v["cert/cells"] = rec["cells"]
        for stage, s in rec["seconds_by_stage"].items():
            v[f"cert/seconds/{stage}"] = s
        v["cert/slackness_upper"] = rec["slackness_upper"]
        v["cert/slackness_lower"] = rec["slackness_lower"]
        width = len(str(rec["horizon"]))
        for side in ("upper", "lower"):
            for k, s in enumerate(rec[f"slackness_{side}_per_step"][1:], start=1):
                key = f"cert/slackness_{side}/step_{k:0{width}d}"
                v[key], ex[key] = s, _NOT_TEXT
        for name, w in rec["width"].items():
            v[f"cert/width/{name}"] = w
        for name, w in rec["width_ratio"].items():
            v[f"cert/width_ratio/{name}"] = w
        v["cert/undecided"] = rec["undecided"]
        for p in rec["properties"]:
            v[f"cert/property/{p['variable']}"] = VERDICTS[p["status"]]
        for key, img in images.items():
            v[key], ex[key] = Image(img, "HWC"), _IMAGE
        if rec.get("figure_error"):
            self.logger.log(f"cert at {t} steps: the figure failed: {rec['figure_error']}")
        if self.verbose >= 1:
            done = rec["horizon_done"]
            cut = "" if done == rec["horizon"] else f", {done} of {rec['horizon']} steps"
            print(
                f"cert at {t}: {rec['escapes']} escapes, final widths "
                f"{np.round(list(rec['width'].values()), 4).tolist()} ({rec['seconds']:.1f} s"
                f"{cut}{lag})",
                file=sys.stderr,
            )
            if rec.get("figure_error"):
                print(f"cert at {t}: the figure failed: {rec['figure_error']}", file=sys.stderr)
        self._write(t, v, ex)

    def _write(self, step: int, values: dict, excluded: dict | None = None) -> None:
        """Write `values` at `step` to every key-value output of the logger (what
        `Logger.dump(step)` does, without the values training has recorded meanwhile)."""
        logger = self.logger
        if logger is None or logger.level == DISABLED:
            return
        values = {k: v for k, v in values.items() if v is not None}
        excluded = {k: (excluded or {}).get(k, ("",)) for k in values}
        for fmt in logger.output_formats:
            if isinstance(fmt, KVWriter):
                try:
                    fmt.write(values, excluded, step)
                except Exception as err:  # noqa: BLE001 (a log output must not stop training)
                    warnings.warn(
                        f"CertCallback: {type(fmt).__name__} could not write the cert/ record: "
                        f"{one_line(err)}",
                        stacklevel=2,
                    )

    def _scalar_layout(self) -> None:
        """TensorBoard's Custom Scalars tab: one chart per horizon step's slackness, the stage
        times and the width ratios, each across training."""
        layout = {
            "cert": {
                "upper slackness, by horizon step": [
                    "Multiline",
                    [r"cert/slackness_upper/step_\d+"],
                ],
                "lower slackness, by horizon step": [
                    "Multiline",
                    [r"cert/slackness_lower/step_\d+"],
                ],
                "seconds by stage": ["Multiline", [r"cert/seconds/.+"]],
                "width ratio by variable": ["Multiline", [r"cert/width_ratio/.+"]],
            }
        }
        for fmt in getattr(self.logger, "output_formats", ()):
            if isinstance(fmt, TensorBoardOutputFormat) and not getattr(fmt, "_is_closed", 0):
                with contextlib.suppress(Exception):
                    fmt.writer.add_custom_scalars(layout)


# ---------------------------------------------------------------------------- checks
def _whole(v) -> int | None:
    """`v` as an int if it is a whole number (NumPy's integers, and 2e4 as SB3's
    `total_timesteps` takes it, included), else None."""
    if isinstance(v, (bool, np.bool_)):
        return None
    if isinstance(v, numbers.Integral):
        return int(v)
    if isinstance(v, float) and math.isfinite(v) and v.is_integer():
        return int(v)
    return None


def _pair(v, what: str, finite: bool) -> tuple[float, float]:
    try:
        lo, hi = (float(t) for t in v)
    except (TypeError, ValueError):
        raise ValueError(f"CertCallback: {what} must be (lo, hi), got {v!r}") from None
    bad = math.isnan(lo) or math.isnan(hi) or lo > hi
    if bad or (finite and not (math.isfinite(lo) and math.isfinite(hi))):
        kind = "finite numbers" if finite else "numbers, not NaN,"
        raise ValueError(f"CertCallback: {what} must be (lo, hi), {kind} with lo <= hi; got {v!r}")
    return lo, hi


def _check_box(box, names) -> dict:
    if box is None:
        raise ValueError(f"CertCallback: initial_box is required: (lo, hi) for each of {names}")
    if not isinstance(box, dict):
        rows = np.asarray(box, dtype=object)
        if rows.ndim != 2 or rows.shape != (len(names), 2):
            raise ValueError(
                f"CertCallback: initial_box must be {{name: (lo, hi)}} or ({len(names)}, 2) for "
                f"{names}, got {box!r}"
            )
        box = dict(zip(names, rows.tolist(), strict=True))
    missing = [n for n in names if n not in box]
    unknown = [n for n in box if n not in names]
    if missing or unknown:
        raise ValueError(
            f"CertCallback: initial_box needs {names}; missing {missing}, unknown {unknown}"
        )
    return {n: _pair(box[n], f"initial_box[{n!r}]", finite=True) for n in names}


def _check_properties(properties, names) -> dict | None:
    if properties is None:
        return None
    if not isinstance(properties, dict):
        raise TypeError(
            f"CertCallback: properties must be {{state variable: (lo, hi)}}, got {properties!r}"
        )
    unknown = [n for n in properties if n not in names]
    if unknown:
        raise ValueError(
            f"CertCallback: properties on unknown state variables {unknown}; variables are {names}"
        )
    return {n: _pair(v, f"property {n!r}", finite=False) for n, v in properties.items()}


def _check_nuisance(nuisance) -> dict | None:
    if nuisance is None:
        return None
    if not isinstance(nuisance, dict):
        raise TypeError(f"CertCallback: nuisance must be {{name: (lo, hi)}}, got {nuisance!r}")
    unknown = [k for k in nuisance if k not in NUISANCE]
    if unknown:
        raise ValueError(
            f"CertCallback: unknown nuisance parameters {unknown}; known: {list(NUISANCE)}"
        )
    return {k: _pair(v, f"nuisance {k!r}", finite=True) for k, v in nuisance.items()}


def _check_custom(env, scene, system, image_size):
    """Your own environment: the wrapper, its scene (the wrapper's by default) and the System,
    consistent with each other."""
    from certgym.dynamics import System
    from certgym.wrappers import EntityLayerObservation

    if env is None:
        raise TypeError(
            "CertCallback: env is needed: a built-in environment name "
            "(CertCallback('pendulum', 25, box)) or, with scene= and system=, the "
            "EntityLayerObservation your policy observes"
        )
    if not isinstance(env, EntityLayerObservation):
        raise TypeError(
            "CertCallback: env must be a built-in environment name or the "
            f"EntityLayerObservation the policy observes, got {type(env).__name__}"
        )
    if scene is None:
        scene = env.scene
    if not isinstance(scene, Scene):
        raise TypeError(f"CertCallback: scene must be a certgym Scene, got {type(scene).__name__}")
    if system is None:
        raise TypeError(
            "CertCallback: your own environment needs system=certgym.dynamics.System(...), its "
            "step function written with certgym.ops"
        )
    if not isinstance(system, System):
        raise TypeError(
            f"CertCallback: system must be a certgym.dynamics.System, got {type(system).__name__}"
        )
    if tuple(system.state_names) != tuple(scene.state_names):
        raise ValueError(
            f"CertCallback: the system's state {system.state_names} differs from the scene's "
            f"{scene.state_names}"
        )
    if env.scene.state_names != scene.state_names or env.scene.size != scene.size:
        raise ValueError(
            f"CertCallback: env renders {env.scene.state_names} at {env.scene.size} px but the "
            f"scene is {scene.state_names} at {scene.size} px"
        )
    if image_size is not None and check_size(image_size, "CertCallback") != scene.size:
        raise ValueError(
            f"CertCallback: image_size={image_size} but the scene is {scene.size} px (leave "
            "image_size out with your own scene)"
        )
    return scene, system, env


def _check_model(model, system, env) -> str:
    """The model's action kind; a model that cannot drive this env fails every run, so it
    stops training before it starts."""
    from certgym.policy import action_kind

    try:
        action = action_kind(model)
    except ValueError as err:
        raise ValueError(f"CertCallback: {err}") from None
    if action != system.action:
        raise ValueError(
            f"CertCallback: the model has {action} actions but {system.name!r} has "
            f"{system.action} ones"
        )
    vecnorm = model.get_vec_normalize_env()
    if vecnorm is not None and vecnorm.norm_obs:
        # the policy acts on normalised observations, the verification on the rendered ones
        raise ValueError(
            "CertCallback: the model's env normalises observations (VecNormalize with "
            "norm_obs=True), so the verified closed loop would not be the trained one; use "
            "VecNormalize(..., norm_obs=False) (rewards only, as the train app does)"
        )
    got, want = model.observation_space.shape, env.observation_space.shape
    if got != want:
        raise ValueError(
            f"CertCallback: the model observes shape {got} but the env gives {want} (at "
            f"{env.scene.size} px); was it made for another image size?"
        )
    return action
