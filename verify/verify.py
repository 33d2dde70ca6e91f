"""Verify a PPO vision controller: T-step reachable boxes of its closed loop (Hydra app).

    python verify/verify.py env=pendulum image_size=25 horizon=10 policy.path=PATH.zip \
        hydra.run.dir=DIR

Writes `DIR/reach.json` (boxes per step, per-cell boxes, timings, slackness, the soundness
check, properties), `DIR/reach.png` (the reachable-set figure) and `DIR/samples.npz` (the
sampled closed-loop states). Without `policy.path`, the shipped policy for the env and size in
results/policies/ is verified. See conf/verify_app.yaml and conf/verify/ for the options.
"""

import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from certgym.apps import AppError, verify


@hydra.main(config_path="../conf", config_name="verify_app", version_base=None)
def main(cfg: DictConfig) -> None:
    try:
        verify(cfg, Path(HydraConfig.get().runtime.output_dir))
    except AppError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
