"""An incremental residual: the agent's action is the rate of a residual it holds (integral action).

The paper's composition adds the agent's residual of step ``t`` to the nominal of step ``t`` (Sec. III-F).
Under a low-gain controller a single 0.1 s residual barely moves the robot, so a critic sees almost no
difference between two actions of one step. :class:`IntegratedResidual` lets the agent move a residual it
keeps instead,

.. math::
    r_{t+1} = \\mathrm{clip}(r_t + \\kappa\\, \\beta_t\\, u_t, -1, 1), \\qquad r_0 = 0,

where :math:`u_t \\in [-1, 1]^A` is the agent's action and :math:`\\kappa` the rate; the composition then
receives :math:`r_{t+1}` as its residual. An action's effect lasts until a later action undoes it, and a
policy proportional to the error is an integral controller (which removes the steady-state error that
friction and an unmodelled payload leave under low gains). The residual accumulates only where the gate is
open (``beta``), so it starts at 0 where the residual starts to act.

The held residual is per-env state: it is written to the observation (and the state spec) under
``state_key`` at every reset (0) and step, so the policy sees it and batched/partially reset envs keep it.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite
from torchrl.envs.transforms import Transform

from ._base import require_key

__all__ = ["IntegratedResidual"]


class IntegratedResidual(Transform):
    """Turns the agent's action into the rate of a held residual in ``[-1, 1]^A`` (see the module doc).

    Append it after the composition (:class:`PoseComposition` or :class:`ResidualAction`): its inverse then
    runs first and hands the composition the held residual.

    Args:
        rate: :math:`\\kappa > 0`, the largest change of the held residual per step (in units of the range).
        action_key: the agent's action (``[*B, A]`` in ``[-1, 1]``).
        state_key: where the held residual ``[*B, A]`` is written (observation and state).
        beta_key: the gate's ``beta`` ``[*B, 1]``; ``None`` integrates everywhere.

    Raises:
        ValueError: for ``rate <= 0``, or a missing/mis-shaped key at run time.
    """

    def __init__(
        self,
        rate: float,
        action_key: str = "action",
        state_key: str = "residual_state",
        beta_key: str | None = "beta",
    ):
        rate = float(rate)
        if not rate > 0.0:
            raise ValueError(f"IntegratedResidual: rate must be > 0, got {rate}")
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.rate, self.action_key, self.state_key, self.beta_key = rate, action_key, state_key, beta_key
        self._next_key = f"_{state_key}_next"

    # -- specs --------------------------------------------------------------------------------------------
    def _dim(self) -> int:
        return int(self.parent.full_action_spec[self.action_key].shape[-1])

    def _spec(self, shape: torch.Size, device) -> Bounded:
        return Bounded(-1.0, 1.0, shape=(*shape, self._dim()), dtype=torch.float32, device=device)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.state_key] = self._spec(observation_spec.shape, observation_spec.device)
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        input_spec = super().transform_input_spec(input_spec)
        if input_spec["full_state_spec"] is None:
            input_spec["full_state_spec"] = Composite(shape=input_spec.shape, device=input_spec.device)
        input_spec["full_state_spec", self.state_key] = self._spec(input_spec.shape, input_spec.device)
        return input_spec

    # -- reset, inverse, step -----------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        shape = (*tensordict_reset.batch_size, self._dim())
        return tensordict_reset.set(self.state_key, torch.zeros(shape, device=tensordict_reset.device))

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        name = type(self).__name__
        rate_action = require_key(tensordict, self.action_key, name)  # [*B, A]
        held = require_key(tensordict, self.state_key, name, rate_action.shape[-1])  # [*B, A]
        step = self.rate * rate_action.clamp(-1.0, 1.0)
        if self.beta_key is not None:
            step = step * require_key(tensordict, self.beta_key, name, 1).to(step.dtype)  # [*B, 1]
        held = (held.to(step.dtype) + step).clamp(-1.0, 1.0)  # r_{t+1} [*B, A]
        tensordict.set(self._next_key, held)
        return tensordict.set(self.action_key, held)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # tensordict is what the base env received (after the inverses): it carries r_{t+1}
        return next_tensordict.set(self.state_key, tensordict.get(self._next_key).to(torch.float32))
