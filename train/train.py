"""Train a PPO vision controller on a certgym pixel environment (Hydra app).

    python train/train.py env=cartpole image_size=25 [policy=paper6] [train=quick]
    python train/train.py env=pendulum image_size=50 train.out=results/policies/pendulum_50px.zip

The run directory gets `model.zip`, `train.json` (the evaluation) and, with
`train.tensorboard=true`, TensorBoard logs under `tb/`. `train.out` also saves a copy for
shipping (the actor as trained; critic and optimizer state zeroed).
"""

import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from certgym.apps import AppError, train


@hydra.main(config_path="../conf", config_name="train_app", version_base=None)
def main(cfg: DictConfig) -> None:
    try:
        train(cfg, Path(HydraConfig.get().runtime.output_dir))
    except AppError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
