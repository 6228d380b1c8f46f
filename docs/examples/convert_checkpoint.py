"""Convert a checkpoint of the earlier format (pickled NumPy arrays and TensorDicts) to the current one.

The earlier format can only be read by a full unpickle, which runs whatever code the file names. Run this
once, and only on a file whose author you trust::

    python docs/examples/convert_checkpoint.py outputs/<date>/<run>/checkpoint.pt

It rewrites the file in place (atomically) with the RNG states as tensors and numbers and the directional
targets as nested dicts of tensors, so that ``train.py resume=true`` and the diagnostics read it with
``torch.load(weights_only=True)``. The original is kept as ``checkpoint.pt.old``.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import shutil
import sys
from pathlib import Path

import torch
from tensordict import TensorDictBase

from torchrl_residual.training.checkpoint import (
    load_checkpoint,
    numpy_state_to_plain,
    python_state_to_plain,
    save_checkpoint,
    tensordict_to_plain,
)


def convert(state: dict) -> dict:
    """The earlier format's ``state`` in the current one."""
    rng = dict(state["rng"])
    if isinstance(rng["numpy"], tuple):
        rng["numpy"] = numpy_state_to_plain(rng["numpy"])
    if isinstance(rng["python"], tuple):
        rng["python"] = python_state_to_plain(rng["python"])
    env_rng = state.get("env_rng")
    if env_rng is not None and isinstance(env_rng.get("numpy"), tuple):
        env_rng = {**env_rng, "numpy": numpy_state_to_plain(env_rng["numpy"])}
    learner = dict(state["learner"])
    targets = learner.get("targets")
    if targets is not None:
        targets = dict(targets)
        for key in ("episodes", "raw"):  # lists of TensorDicts -> nested dicts of tensors
            tds = targets.get(key, [])
            targets[key] = [tensordict_to_plain(t) if isinstance(t, TensorDictBase) else t for t in tds]
        learner["targets"] = targets
    return {**state, "rng": rng, "env_rng": env_rng, "learner": learner}


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path, help="the checkpoint.pt to convert (trusted)")
    args = parser.parse_args(argv)
    path = args.checkpoint
    if not path.is_file():
        parser.error(f"checkpoint: no file {str(path)!r}")
    record = torch.load(path, map_location="cpu", weights_only=False)  # trusted by the user who runs this
    if not isinstance(record, dict) or not {"sha256", "state"} <= set(record):
        parser.error(f"checkpoint: {str(path)!r} is not a training checkpoint")
    if hashlib.sha256(record["state"]).hexdigest() != record["sha256"]:
        parser.error(f"checkpoint: {str(path)!r} is damaged (its contents do not match their SHA-256)")
    state = torch.load(io.BytesIO(record["state"]), map_location="cpu", weights_only=False)
    shutil.copy2(path, path.with_name(path.name + ".old"))
    save_checkpoint(path, convert(state))
    load_checkpoint(path)  # weights-only, as a resume reads it
    print(f"{path}: converted (the original is {path.name}.old)")
    return path


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
