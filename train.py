"""Train the residual policy on the ProMP nominal (paper Sec. IV): ``python train.py adaptation=variance``.

Groups: ``adaptation`` (nominal, always, variance, distance, time, delayed), ``env`` (ubongo, toy),
``agent`` (sac_directional, the default; sac, the paper's; directional), ``logger`` (wandb, csv, none);
``python train.py --cfg job`` prints every key. Multirun:
``python train.py -m adaptation=nominal,always,variance,distance seed=0,1,2,3,4``. Outputs (metrics.csv,
summary.json, learning_curves.png, promp.png, final_policy.mp4, checkpoint.pt) go to Hydra's run dir.
``python train.py resume=true hydra.run.dir=DIR [total_frames=N]`` continues the run in DIR with its own
config; its ``.hydra/`` records stay those of the run's first start.
"""

import sys

from torchrl_residual.envs import headless_rendering

headless_rendering()  # before dm_control is imported

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

import torchrl_residual.training.config  # noqa: E402, F401  (registers the config schemas)


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
def main(cfg: DictConfig) -> float:
    from torchrl_residual.training import train
    from torchrl_residual.training.validation import UsageError

    hydra_cfg = HydraConfig.get()
    try:
        summary = train(cfg, hydra_cfg.runtime.output_dir, overrides=list(hydra_cfg.overrides.task))
    except UsageError as err:  # a bad value or run dir: the message, not a traceback
        print(f"train.py: error: {err}", file=sys.stderr)
        sys.exit(2)
    last20 = summary.get("train/success_last20")
    last20 = "-" if last20 is None else f"{last20:.2f}"
    print(
        f"{hydra_cfg.runtime.output_dir}: final eval success {summary['eval/success_rate']:.2f} "
        f"(best {summary['best/success_rate']:.2f}), training-episode success over the last 20 "
        f"{last20}, {summary['frames']} frames in {summary['wall_clock_s']:.0f} s"
    )
    return summary["eval/success_rate"]


def _is_resume(argument: str) -> bool:
    key, _, value = argument.partition("=")
    return key.lstrip("+") == "resume" and value.lower() in ("true", "yes", "on", "1")


if __name__ == "__main__":
    if any(_is_resume(a) for a in sys.argv[1:]):  # keep the run's own .hydra/ config and overrides
        sys.argv.append("hydra.output_subdir=null")
    main()
