r"""Temporally correlated exploration for the residual SAC actor (the collector's policy, not the loss).

The insertion is slow under the low-gain controller: one residual held for 0.1 s barely moves the block,
and white noise drawn afresh at every 10 Hz step averages out before the arm responds. Off-policy SAC only
needs the collected actions to come from some behaviour policy, so the collector may draw the actor's
squashed Gaussian with noise that is correlated in time (Eberhard et al. 2023, "Pink noise is all you
need"; here the simplest case, an AR(1) process with unit marginal variance):

.. math::
    \epsilon_t = \rho\, \epsilon_{t-1} + \sqrt{1 - \rho^2}\, n_t, \quad n_t \sim \mathcal N(0, I),
    \qquad a_t = \tanh(\mu(s_t) + \sigma(s_t) \odot \epsilon_t),

so each action is still a sample of :math:`\pi(\cdot | s_t)`; only successive samples are dependent.
``rho = 0`` is SAC's white noise. The loss (actor, critics, entropy) is unchanged.

With ``state_dependent=True`` the AR(1) process runs on a matrix instead (generalized state-dependent
exploration, Raffin et al. 2021, here on the observation itself):

.. math::
    W_t = \rho\, W_{t-1} + \sqrt{1 - \rho^2}\, N_t, \quad N_t \sim \mathcal N(0, I_{A \times F}), \qquad
    \epsilon_t = W_t\, \phi(s_t) / \lVert \phi(s_t) \rVert, \quad \phi(s) = [s, 1],

so that, with ``rho`` near 1, an episode explores one affine feedback law of the observation (the kind of
law the task needs, docs/training-notes.md Sec. 1) rather than one open-loop noise sequence. Each
``epsilon_t`` is still ``N(0, I)`` for a given state, so each action remains a sample of the policy.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import ProbabilisticActor

__all__ = ["CorrelatedExploration", "HeldResidual"]


class CorrelatedExploration(TensorDictModuleBase):
    """The collector policy: ``actor``'s squashed Gaussian with AR(1) noise of correlation ``rho``.

    Args:
        actor: the SAC :class:`ProbabilisticActor` (writes ``loc``/``scale``, then a ``TanhNormal`` sample).
        rho: correlation of successive noise draws, in ``[0, 1)``.
        reset_key: an integer observation that is 0 at the first step of an episode (``step_count``); the
            noise of those rows is drawn afresh.
        state_dependent: the AR(1) process drives a matrix ``W [*B, A, F]`` applied to the normalised
            ``[observation, 1]`` (see the module docstring) instead of the noise itself.

    Under ``ExplorationType.DETERMINISTIC`` (evaluation) it is the actor itself.
    The noise state (``[*B, A]``, or ``W [*B, A, F]``) of the envs being collected is kept between calls
    (one collector).
    """

    def __init__(
        self,
        actor: ProbabilisticActor,
        rho: float,
        reset_key: str = "step_count",
        state_dependent: bool = False,
    ):
        super().__init__()
        if not 0.0 <= float(rho) < 1.0:
            raise ValueError(f"rho: expected a correlation in [0, 1), got {rho!r}")
        self.actor, self.rho, self.reset_key = actor, float(rho), reset_key
        self.state_dependent = bool(state_dependent)
        self.in_keys = [*actor.in_keys, reset_key]
        self.out_keys = list(actor.out_keys)
        self._noise: torch.Tensor | None = None
        dist = actor.module[-1]  # the ProbabilisticTensorDictModule holding the TanhNormal's bounds
        kwargs = getattr(dist, "distribution_kwargs", {})
        self._low, self._high = kwargs.get("low", -1.0), kwargs.get("high", 1.0)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        white = self.rho == 0.0 and not self.state_dependent  # SAC's own sample
        if white or exploration_type() in (ExplorationType.DETERMINISTIC, ExplorationType.MODE):
            return self.actor(tensordict)
        tensordict = self.actor.module[0](tensordict)  # writes loc, scale [*B, A]
        loc, scale = tensordict.get("loc"), tensordict.get("scale")
        if self.state_dependent:
            obs = tensordict.get(self.actor.in_keys[0]).reshape(*loc.shape[:-1], -1)  # [*B, D]
            features = torch.cat([obs, torch.ones_like(obs[..., :1])], -1)  # [*B, F], F = D + 1
            features = features / features.norm(dim=-1, keepdim=True)
            shape = (*loc.shape, features.shape[-1])  # [*B, A, F]
        else:
            shape = loc.shape  # [*B, A]
        fresh = torch.randn(shape, dtype=loc.dtype, device=loc.device)
        noise = self._noise
        if noise is None or noise.shape != shape:
            noise = fresh
        else:
            first = tensordict.get(self.reset_key).reshape(*loc.shape[:-1], -1)[..., :1] == 0  # [*B, 1]
            if self.state_dependent:
                first = first.unsqueeze(-1)  # [*B, 1, 1]
            noise = torch.where(first, fresh, self.rho * noise + math.sqrt(1.0 - self.rho**2) * fresh)
        self._noise = noise
        eps = (noise @ features.unsqueeze(-1)).squeeze(-1) if self.state_dependent else noise  # [*B, A]
        unit = torch.tanh(loc + scale * eps)  # [*B, A] in (-1, 1)
        low, high = self._low, self._high
        action = low + (high - low) * (unit + 1.0) / 2.0
        return tensordict.set("action", action.detach())


class HeldResidual(TensorDictModuleBase):
    """Decides the residual every ``hold_steps`` policy steps and holds it in between (a semi-MDP).

    Under the low-gain controller one 0.1 s residual barely moves the block, so the critic's
    ``Q(s, a) - Q(s, a')`` for a single step is small next to its fitting error; held for ``k`` steps, the
    same decision moves the block ``k`` times as far and the episode has ``k`` times fewer decisions. The
    nominal and the gate still run at every policy step (10 Hz); only the agent's residual is held. The
    replay then stores one transition per decision with the ``k``-step return
    (:func:`~torchrl_residual.training.replay.decision_transitions`), and the evaluation uses this same
    wrapper around the deterministic actor. ``hold_steps = 1`` is the paper's 10 Hz residual.

    Args:
        policy: the policy writing ``action`` (the actor, or :class:`CorrelatedExploration`).
        hold_steps: ``k >= 1``; decisions are taken where ``step_count % k == 0``.
        step_key: the integer step counter of the env, 0 at an episode's first step.
    """

    def __init__(self, policy: TensorDictModuleBase, hold_steps: int, step_key: str = "step_count"):
        super().__init__()
        if isinstance(hold_steps, bool) or not isinstance(hold_steps, int) or hold_steps < 1:
            raise ValueError(f"hold_steps: expected a positive integer, got {hold_steps!r}")
        self.policy, self.hold_steps, self.step_key = policy, hold_steps, step_key
        self.in_keys = [*policy.in_keys, step_key]
        self.out_keys = list(policy.out_keys)
        self._held: torch.Tensor | None = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.policy(tensordict)
        if self.hold_steps == 1:
            return tensordict
        action = tensordict.get("action")  # [*B, A]
        step = tensordict.get(self.step_key).reshape(*action.shape[:-1], -1)[..., :1]  # [*B, 1]
        held = self._held
        if held is not None and held.shape == action.shape:
            action = torch.where(step % self.hold_steps == 0, action, held)
        self._held = action
        return tensordict.set("action", action)
