# TorchRL's CSVLogger: every scalar under <run dir>/logs/<adaptation>_seed<seed>/ (no W&B).
backend: csv
