"""Checkpoints of a training run: everything needed to continue it, written atomically.

A checkpoint holds the SAC learner (actor, critics, target critics, log alpha: the ``SACLoss`` state;
the Adam state), the replay buffer contents, the RNG states of torch, NumPy and Python and of the
training env (its NumPy ``RandomState`` for the Ubongo env, its ``torch.Generator`` for the toy env), the
frame count, the logger step, the metrics history and the run's config. It is written to a temporary file
in the same directory and moved into place with ``os.replace``, so a run killed mid-write leaves the
previous checkpoint intact. The state is stored with its SHA-256, so a file damaged later (a bad disk, a
partial copy) is refused by name instead of loading wrong numbers.
"""

from __future__ import annotations

import hashlib
import io
import os
import random
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .envs import innermost_env
from .validation import UsageError

__all__ = [
    "save_checkpoint",
    "load_checkpoint",
    "rng_state",
    "set_rng_state",
    "env_rng_state",
    "set_env_rng_state",
    "CHECKPOINT_NAME",
]

CHECKPOINT_NAME = "checkpoint.pt"


def rng_state() -> dict[str, Any]:
    """RNG states of torch (CPU), NumPy's global generator and Python's ``random``."""
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def env_rng_state(env) -> dict[str, Any] | None:
    """The env's own random state: composer's ``RandomState`` (Ubongo) or the ``torch.Generator`` (toy)."""
    base = innermost_env(env)
    composer_env = getattr(base, "composer_env", None)
    if composer_env is not None:
        return {"numpy": composer_env.random_state.get_state()}
    gen = getattr(base, "rng", None)
    if isinstance(gen, torch.Generator):
        return {"torch": gen.get_state()}
    return None


def set_env_rng_state(env, state: dict[str, Any] | None) -> None:
    if state is None:
        return
    base = innermost_env(env)
    if "numpy" in state:
        base.composer_env.random_state.set_state(state["numpy"])
    if "torch" in state:
        base.rng.set_state(state["torch"])


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> Path:
    """``torch.save`` of ``state`` and its SHA-256 to ``path``, atomically: a temporary file in the same
    folder, then ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = io.BytesIO()
    torch.save(state, payload)
    record = {"sha256": hashlib.sha256(payload.getbuffer()).hexdigest(), "state": payload.getvalue()}
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(record, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint`.

    Raises:
        UsageError: (a ``ValueError``) naming ``path`` if it does not exist, is truncated or damaged, or
            is not a checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"resume: no checkpoint at {str(path)!r}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # a truncated or foreign file
        raise UsageError(f"resume: {str(path)!r} is not a readable checkpoint ({err})") from err
    if isinstance(state, dict) and set(state) == {"sha256", "state"}:
        if hashlib.sha256(state["state"]).hexdigest() != state["sha256"]:
            raise UsageError(f"resume: {str(path)!r} is damaged (its contents do not match their SHA-256)")
        state = torch.load(io.BytesIO(state["state"]), map_location="cpu", weights_only=False)
    if not isinstance(state, dict) or "frames" not in state:
        raise UsageError(f"resume: {str(path)!r} is not a training checkpoint")
    return state
