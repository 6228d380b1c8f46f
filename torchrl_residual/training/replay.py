"""Replay buffer of the residual transitions (paper Sec. IV-A: batch 100).

The buffer stores what :class:`~torchrl.objectives.SACLoss` reads of the transitions the collector
produces from the residual env (:data:`REPLAY_KEYS`): the observation, the agent's own action under
``action`` (the 6-D residual in [-1, 1]), and the next observation, reward and done flags. The composed
pose the env stack records under ``env_action``, the transforms' per-env state and the diagnostics keys
stay out: every stored key is paid for at every sample (a collected step holds about 40 keys).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

__all__ = ["make_replay_buffer", "REPLAY_KEYS", "prepare_for_replay"]

#: The keys stored: a transition as SACLoss and its TD(0) target read it.
REPLAY_KEYS = (
    "observation",
    "action",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
    ("next", "truncated"),
)


def make_replay_buffer(
    batch_size: int = 100, size: int = 1_000_000, device: torch.device | str = "cpu"
) -> TensorDictReplayBuffer:
    """A ``TensorDictReplayBuffer`` (a ``LazyTensorStorage`` of ``size`` on ``device``), batches of
    ``batch_size``.

    Examples:
        >>> rb = make_replay_buffer(batch_size=2, size=10)
        >>> rb.storage.max_size
        10
    """
    for name, v in (("batch_size", batch_size), ("size", size)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name}: expected a positive integer, got {v!r}")
    if size < batch_size:
        raise ValueError(f"size: the buffer ({size}) must hold at least one batch ({batch_size})")
    return TensorDictReplayBuffer(storage=LazyTensorStorage(size, device=device), batch_size=batch_size)


def prepare_for_replay(data: TensorDictBase, action_dim: int | None = None) -> TensorDictBase:
    """Flatten a collected batch ``[*B, T]`` to ``[N]`` transitions of the :data:`REPLAY_KEYS` it has.

    Raises:
        ValueError: if ``action`` is missing or its last dimension is not ``action_dim``.
    """
    action = data.get("action", None)
    if action is None:
        raise ValueError("replay: the collected batch has no 'action' (the agent's residual)")
    if action_dim is not None and action.shape[-1] != action_dim:
        raise ValueError(
            f"replay: 'action' must be the {action_dim}-D residual, got last dim {action.shape[-1]}"
        )
    return data.select(*REPLAY_KEYS, strict=False).reshape(-1)
