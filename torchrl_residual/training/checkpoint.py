"""Checkpoints of a training run: everything needed to continue it, written atomically.

A checkpoint holds the SAC learner (actor, critics, target critics, log alpha: the ``SACLoss`` state;
the Adam state), the replay buffer contents, the RNG states of torch, NumPy and Python and of the
training env (its NumPy ``RandomState`` for the Ubongo env, its ``torch.Generator`` for the toy env), the
frame count, the logger step, the metrics history and the run's config. It is written to a temporary file
in the same directory and moved into place with ``os.replace``, so a run killed mid-write leaves the
previous checkpoint intact. The state is stored with its SHA-256, so a file damaged later (a bad disk, a
partial copy) is refused by name instead of loading wrong numbers.

A checkpoint holds only what ``torch.load(weights_only=True)`` accepts: tensors and plain containers of
numbers and strings. The RNG states are stored as tensors and numbers, TensorDicts as nested dicts of
tensors with their batch size (:func:`tensordict_to_plain`). Every load is ``weights_only=True``, so a
file that needs more (a crafted pickle, or a checkpoint of the earlier format that held NumPy arrays and
TensorDicts) is refused by name and no code of it runs; a SHA-256 proves a file intact, not safe.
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
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.transforms import Transform

from .envs import innermost_env
from .validation import UsageError

__all__ = [
    "save_checkpoint",
    "load_checkpoint",
    "rng_state",
    "set_rng_state",
    "env_rng_state",
    "set_env_rng_state",
    "ResetRandomState",
    "CHECKPOINT_NAME",
    "CHECKPOINT_FORMAT",
    "tensordict_to_plain",
    "tensordict_from_plain",
    "numpy_state_to_plain",
    "numpy_state_from_plain",
    "python_state_to_plain",
]

CHECKPOINT_NAME = "checkpoint.pt"
#: The record's format: 2 holds only weights-only types (format 1, without the key, held pickled objects).
CHECKPOINT_FORMAT = 2


def tensordict_to_plain(td: TensorDictBase) -> dict[str, Any]:
    """A TensorDict as ``{"batch_size": [...], "data": nested dict of tensors}``: weights-only loadable."""
    return {"batch_size": list(td.batch_size), "data": td.to_dict()}


def tensordict_from_plain(plain: dict[str, Any]) -> TensorDict:
    """The inverse of :func:`tensordict_to_plain`."""
    return TensorDict.from_dict(plain["data"], batch_size=plain["batch_size"])


def numpy_state_to_plain(state: tuple) -> dict[str, Any]:
    """NumPy's legacy ``RandomState.get_state()`` tuple as a tensor and plain numbers."""
    name, key, pos, has_gauss, cached = state
    return {"name": str(name), "key": torch.from_numpy(np.asarray(key, dtype=np.int64)), "pos": int(pos),
            "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}  # fmt: skip


def numpy_state_from_plain(state: dict[str, Any]) -> tuple:
    """The inverse of :func:`numpy_state_to_plain`: the tuple ``RandomState.set_state`` takes."""
    key = state["key"].numpy().astype(np.uint32)  # [624] MT19937 words
    return state["name"], key, state["pos"], state["has_gauss"], state["cached_gaussian"]


def python_state_to_plain(state: tuple) -> dict[str, Any]:
    """Python's ``random.getstate()`` tuple (version, 625 ints, None or a float) as plain numbers."""
    version, words, gauss = state
    return {"version": version, "state": list(words), "gauss": gauss}


def rng_state() -> dict[str, Any]:
    """RNG states of torch (CPU), NumPy's global generator and Python's ``random``, as tensors and numbers."""
    return {
        "torch": torch.get_rng_state(),
        "numpy": numpy_state_to_plain(np.random.get_state()),
        "python": python_state_to_plain(random.getstate()),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(numpy_state_from_plain(state["numpy"]))
    python = state["python"]
    random.setstate((python["version"], tuple(python["state"]), python["gauss"]))


def env_rng_state(env) -> dict[str, Any] | None:
    """The env's own random state: composer's ``RandomState`` (Ubongo) or the ``torch.Generator`` (toy)."""
    base = innermost_env(env)
    composer_env = getattr(base, "composer_env", None)
    if composer_env is not None:
        return {"numpy": numpy_state_to_plain(composer_env.random_state.get_state())}
    gen = getattr(base, "rng", None)
    if isinstance(gen, torch.Generator):
        return {"torch": gen.get_state()}
    return None


def set_env_rng_state(env, state: dict[str, Any] | None) -> None:
    if state is None:
        return
    base = innermost_env(env)
    if "numpy" in state:
        base.composer_env.random_state.set_state(numpy_state_from_plain(state["numpy"]))
    if "torch" in state:
        base.rng.set_state(state["torch"])


class ResetRandomState(Transform):
    """Keeps the training env's random state as it was just before its last reset (:attr:`state`).

    A checkpoint stores that state, so a resumed run's first reset draws the start the interrupted run drew
    last: at an episode boundary (the collector has already reset the env for the next episode) the
    resumed run continues exactly as the uninterrupted one; mid-episode it replays the open episode's start.
    """

    def __init__(self):
        super().__init__()
        self.state: dict[str, Any] | None = None

    def _reset_env_preprocess(self, tensordict):
        self.state = env_rng_state(self.parent)  # before the base env draws the new start
        return tensordict


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> Path:
    """``torch.save`` of ``state`` and its SHA-256 to ``path``, atomically: a temporary file in the same
    folder, then ``os.replace``.

    Raises:
        ValueError: if ``state`` holds anything ``torch.load(weights_only=True)`` would refuse (checked
            before the file is touched, so a checkpoint is never written that cannot be loaded).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = io.BytesIO()
    torch.save(state, payload)
    try:
        torch.load(io.BytesIO(payload.getvalue()), map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(f"checkpoint: the state holds a type weights-only loading refuses ({err})") from err
    record = {
        "format": CHECKPOINT_FORMAT,
        "sha256": hashlib.sha256(payload.getbuffer()).hexdigest(),
        "state": payload.getvalue(),
    }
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
    """Load a checkpoint written by :func:`save_checkpoint`, with ``torch.load(weights_only=True)`` only.

    Raises:
        UsageError: (a ``ValueError``) naming ``path`` if it does not exist, is truncated or damaged, is
            not a checkpoint, or holds objects beyond tensors and plain containers (a crafted pickle, or the
            earlier format: refused before any of its code runs).
    """
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"resume: no checkpoint at {str(path)!r}")
    record = _load_weights_only(path, path)
    if not isinstance(record, dict) or not {"sha256", "state"} <= set(record):
        raise UsageError(f"resume: {str(path)!r} is not a training checkpoint")
    payload = record["state"]
    if not isinstance(payload, bytes) or hashlib.sha256(payload).hexdigest() != record["sha256"]:
        raise UsageError(f"resume: {str(path)!r} is damaged (its contents do not match their SHA-256)")
    if record.get("format") != CHECKPOINT_FORMAT:
        raise UsageError(
            f"resume: {str(path)!r} is a checkpoint of the earlier format, whose state only a full unpickle "
            f"reads, and that can run code; it was not loaded. Rerun the run, or, if you trust whoever wrote "
            f"the file, convert it once with docs/examples/convert_checkpoint.py {str(path)!r}"
        )
    state = _load_weights_only(io.BytesIO(payload), path)
    if not isinstance(state, dict) or "frames" not in state:
        raise UsageError(f"resume: {str(path)!r} is not a training checkpoint")
    return state


def _load_weights_only(source, path: Path) -> Any:
    try:
        return torch.load(source, map_location="cpu", weights_only=True)
    except Exception as err:
        unsafe = _unsafe_globals(source)
        if unsafe:  # the classes or functions the file names; weights-only ran none of them
            raise UsageError(
                f"resume: {str(path)!r} holds objects other than tensors and plain containers; it was "
                f"refused without running any of its code ({', '.join(unsafe)})"
            ) from None
        raise UsageError(f"resume: {str(path)!r} is not a readable checkpoint ({err})") from err


def _unsafe_globals(source) -> list[str]:
    """The globals a checkpoint's pickle names beyond weights-only's allowlist (read, never called)."""
    if hasattr(source, "seek"):
        source.seek(0)
    try:
        return torch.serialization.get_unsafe_globals_in_checkpoint(source)
    except Exception:  # not a torch.save file at all
        return []
