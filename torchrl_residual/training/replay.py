"""Replay buffer of the residual SAC agent (paper Sec. IV-A: batch 100, 100 initial samples).

The buffer stores the transitions the collector produces from the residual env: the agent's own action
under ``action`` (the 6-D residual in [-1, 1], what :class:`~torchrl.objectives.SACLoss` trains on), never
the composed pose, which the env stack records under ``env_action`` and the buffer drops. Per-env
transform state that only the env needs (the conditioned ProMP weights) is dropped as well.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.postprocs import MultiStep

__all__ = [
    "make_replay_buffer",
    "DROPPED_KEYS",
    "prepare_for_replay",
    "n_step_returns",
    "decision_transitions",
    "potential_shaping",
    "action_penalty",
]

_DONE_KEYS = ("done", "terminated", "truncated")

#: Keys (at the root and under ``next``) not stored: the composed env pose and the nominal's per-env state.
DROPPED_KEYS = ("env_action", "nominal_weights", "collector")


def make_replay_buffer(batch_size: int = 100, size: int = 1_000_000) -> TensorDictReplayBuffer:
    """A ``TensorDictReplayBuffer`` (``LazyTensorStorage`` of ``size``), batches of ``batch_size``."""
    for name, v in (("batch_size", batch_size), ("size", size)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name}: expected a positive integer, got {v!r}")
    if size < batch_size:
        raise ValueError(f"size: the buffer ({size}) must hold at least one batch ({batch_size})")
    return TensorDictReplayBuffer(storage=LazyTensorStorage(size), batch_size=batch_size)


def n_step_returns(data: TensorDictBase, gamma: float, n_steps: int) -> TensorDictBase:
    r"""n-step transitions of a collected batch ``[*B, T]`` (:class:`~torchrl.data.postprocs.MultiStep`).

    ``("next", "reward")`` becomes :math:`\sum_{k<m} \gamma^k r_{t+k}` and ``next`` the observation
    :math:`m \le n` steps ahead (fewer where the episode or the batch ends first); ``steps_to_next_obs``
    holds ``m``, which TorchRL's TD(0) estimator turns into the bootstrap discount :math:`\gamma^m`.
    ``MultiStep`` leaves the done flags at step ``t``; here they are taken from step ``t + m - 1`` as well,
    so a transition whose window reaches a termination (the insertion) does not bootstrap from the
    terminal observation.
    """
    if isinstance(n_steps, bool) or not isinstance(n_steps, int) or n_steps < 1:
        raise ValueError(f"n_steps: expected a positive integer, got {n_steps!r}")
    if n_steps == 1:
        return data
    done = {k: data.get(("next", k)) for k in _DONE_KEYS if ("next", k) in data.keys(True)}  # [*B, T, 1]
    out = MultiStep(gamma=gamma, n_steps=n_steps)(data)
    steps = out.get("steps_to_next_obs").reshape(data.shape)  # [*B, T], m in 1..n
    last = torch.arange(data.shape[-1]).expand(data.shape) + steps - 1  # [*B, T], index of step t + m - 1
    for key, flag in done.items():  # [*B, T, 1]
        out.set(("next", key), flag.gather(len(data.shape) - 1, last.unsqueeze(-1).expand_as(flag)))
    return out


def potential_shaping(
    data: TensorDictBase,
    potential: Callable[[torch.Tensor], torch.Tensor],
    gamma: float,
    key: str = "interest_pose",
) -> TensorDictBase:
    r"""Potential-based reward shaping (Ng et al. 1999) of a collected batch, in a copy.

    ``r' = r + gamma (1 - terminated) Phi(s') - Phi(s)`` with ``Phi = potential(data[key])`` ``[*B, T, D] ->
    [*B, T]``; a terminal state has potential 0, truncation bootstraps. Any potential of the state leaves the
    optimal policy unchanged; ``Phi(s) = r(s) / (1 - gamma)``, the value of staying at ``s`` forever under the
    paper's dense reward, removes most of the state's part of ``Q``: the shaped return is the discounted
    progress ``(r_t - r_{t-1}) / (1 - gamma)`` plus, at a success, the cost the episode no longer pays. The
    critic then fits what the action changes rather than how far a state is from the goal (Q's spread
    across states is otherwise a hundred times the effect of one residual, see ``docs/training-notes.md``).

    Raises:
        ValueError: if ``key`` or ``("next", key)`` is missing.
    """
    if key not in data.keys() or ("next", key) not in data.keys(True):
        raise ValueError(f"potential_shaping: the collected batch needs {key!r} and ('next', {key!r})")
    reward = data.get(("next", "reward"))  # [*B, T, 1]
    phi = potential(data.get(key)).reshape(reward.shape)  # [*B, T, 1]
    phi_next = potential(data.get(("next", key))).reshape(reward.shape)
    terminated = data.get(("next", "terminated"), None)
    alive = 1.0 if terminated is None else (~terminated.reshape(reward.shape)).to(reward.dtype)
    out = data.copy()
    out.set(("next", "reward"), reward + gamma * alive * phi_next - phi)
    return out


def action_penalty(data: TensorDictBase, coef: float) -> TensorDictBase:
    r"""``r' = r - coef ||a||^2`` on the agent's action in ``[-1, 1]^A``, in a copy (the stored reward only).

    A quadratic cost on the residual (a common residual-RL regulariser): the critic then sees an exactly
    known, state-independent curvature in the action, which bounds how far it extrapolates towards the corners
    of the action box, where the actor otherwise parks saturated biases (``docs/training-notes.md``).

    Raises:
        ValueError: on a negative ``coef``.
    """
    if not coef >= 0:
        raise ValueError(f"action_penalty: expected a coefficient >= 0, got {coef!r}")
    if coef == 0:
        return data
    reward = data.get(("next", "reward"))  # [*B, T, 1]
    cost = data.get("action").pow(2).sum(-1, keepdim=True).to(reward.dtype)  # [*B, T, 1]
    out = data.copy()
    out.set(("next", "reward"), reward - coef * cost)
    return out


def decision_transitions(
    data: TensorDictBase, gamma: float, n_steps: int = 1, hold_steps: int = 1, step_key: str = "step_count"
) -> TensorDictBase:
    """Transitions between the agent's decisions, for a residual held ``hold_steps`` steps (``HeldResidual``).

    The ``n_steps * hold_steps``-step returns of :func:`n_step_returns`, kept at the decision steps only
    (``step_count % hold_steps == 0``). With ``hold_steps = 1`` this is :func:`n_step_returns` itself.
    """
    if isinstance(hold_steps, bool) or not isinstance(hold_steps, int) or hold_steps < 1:
        raise ValueError(f"hold_steps: expected a positive integer, got {hold_steps!r}")
    out = n_step_returns(data, gamma, n_steps * hold_steps)
    if hold_steps == 1:
        return out
    step = out.get(step_key, None)
    if step is None:
        raise ValueError(f"replay: hold_steps needs the env's {step_key!r} in the collected batch")
    return out[(step.reshape(*out.shape, -1)[..., 0] % hold_steps) == 0]


def prepare_for_replay(
    data: TensorDictBase, action_dim: int | None = None, reward_scale: float = 1.0, gated_only: bool = False
) -> TensorDictBase:
    """Flatten a collected batch ``[*B, T]`` to ``[N]`` transitions and drop :data:`DROPPED_KEYS`.

    ``reward_scale`` multiplies ``("next", "reward")`` in the stored copy only (SAC's reward scale,
    Haarnoja et al. 2018): the critic learns values of order 10 instead of 1000, while every logged
    return stays the paper's reward.

    ``gated_only`` keeps only the transitions whose residual can reach the env (``beta > 0`` at the step or at
    the next observation, so the window of an n-step or held decision that opens the gate is kept): where
    the gate is closed the action has no effect, ``Q(s, a) = V(s)`` for every ``a``, and those states only
    dilute the critic's fit and the actor's entropy budget.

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
    drop = [k for k in DROPPED_KEYS if k in data.keys()]
    drop += [("next", k) for k in DROPPED_KEYS if ("next", k) in data.keys(True)]
    out = data.exclude(*drop).reshape(-1)
    if gated_only:
        beta = out.get("beta", None)
        if beta is None:
            raise ValueError("replay: gated_only needs the gate's 'beta' in the collected batch")
        beta = beta.reshape(out.shape[0], -1)
        next_beta = out.get(("next", "beta"), None)
        if next_beta is not None:
            beta = torch.cat([beta, next_beta.reshape(out.shape[0], -1)], -1)
        out = out[beta.gt(0).any(-1)]
    if reward_scale != 1.0:
        out.set(("next", "reward"), out.get(("next", "reward")) * reward_scale)
    return out
