# TorchRL's WandbLogger under <run dir>/wandb (offline by default: wandb sync <that dir> uploads it later).
backend: wandb
mode: offline               # offline works with no account or network; online syncs
project: torchrl-residual
