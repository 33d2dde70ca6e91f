"""Verify a PPO vision controller: T-step reachable sets of its closed loop (Hydra app).

    python verify/verify.py env=pendulum image_size=25 horizon=10 policy.path=PATH.zip \
        hydra.run.dir=DIR
    python verify/verify.py -m env=pendulum,cartpole,acrobot hydra/launcher=joblib

Writes `DIR/reach.json` (boxes per step, per-cell boxes, timings, slackness, the soundness
check, properties), `DIR/reach.png` (the reachable-set figure), `DIR/samples.npz` (the sampled
closed-loop states) and `DIR/verify.log` (the summary printed on screen). Without
`policy.path`, the shipped policy for the env and size in results/policies/ is verified. A
multirun also writes `summary.md` and `summary.json` over its jobs in the sweep directory.
See conf/verify_app.yaml and conf/verify/ for the options. A bad configuration stops with one
line, `error: ...`, before torch is imported.
"""

import hydra
from omegaconf import DictConfig

from certgym.apps import check_launcher, run_app, verify


@hydra.main(config_path="../conf", config_name="verify_app", version_base=None)
def main(cfg: DictConfig) -> None:
    run_app(verify, cfg, "verify")


if __name__ == "__main__":
    check_launcher()  # (a missing launcher plugin: one line, not Hydra's traceback)
    main()
