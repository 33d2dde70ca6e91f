"""Train a PPO vision controller on a certgym pixel environment (Hydra app).

    python train/train.py env=cartpole image_size=25 [policy=paper6] [train=quick]
    python train/train.py env=pendulum image_size=50 train.out=results/policies/pendulum_50px.zip
    python train/train.py env=custom env.factory._target_=mypkg.make_env_parts ...

The run directory gets `model.zip`, `train.json` (the evaluation), `train.log` and, with
`train.tensorboard=true`, TensorBoard logs under `tb/`. `train.out` also saves a copy for
shipping (the actor as trained; critic and optimizer state zeroed). A multirun writes
`summary.md` and `summary.json` over its jobs in the sweep directory.
"""

import hydra
from omegaconf import DictConfig

from certgym.apps import check_launcher, run_app, train


@hydra.main(config_path="../conf", config_name="train_app", version_base=None)
def main(cfg: DictConfig) -> None:
    run_app(train, cfg, "train")


if __name__ == "__main__":
    check_launcher()  # (a missing launcher plugin: one line, not Hydra's traceback)
    main()
