"""Train the residual policy on the ProMP nominal (paper Sec. IV): ``python train.py adaptation=variance``.

Groups: ``adaptation`` (nominal, always, variance, distance, time, delayed), ``env`` (ubongo, toy),
``agent`` (sac), ``logger`` (wandb, csv, none); ``python train.py --cfg job`` prints every key. Multirun:
``python train.py -m adaptation=nominal,always,variance,distance seed=0,1,2,3,4``. Outputs (metrics.csv,
summary.json, learning_curves.png, promp.png, final_policy.mp4, checkpoint.pt) go to Hydra's run dir.
"""

from torchrl_residual.envs import headless_rendering

headless_rendering()  # before dm_control is imported

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

import torchrl_residual.training.config  # noqa: E402, F401  (registers the config schemas)


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> float:
    from torchrl_residual.training import train

    summary = train(cfg, HydraConfig.get().runtime.output_dir)
    return summary["eval/success_rate"]


if __name__ == "__main__":
    main()
