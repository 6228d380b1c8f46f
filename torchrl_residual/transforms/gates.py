"""Adaptation parameters alpha and beta of the residual policy (paper, Sec. III-E).

The composed policy is ``pi(a | s, t) = alpha(s, t) pi_nom(s, t) ⊕ beta(s, t) pi_theta(a | s, t)``.
Each gate is a forward TorchRL transform that writes ``alpha [*B, 1]`` and ``beta [*B, 1]`` (float32)
on reset and on every step, declared as observations, from keys earlier transforms or the env wrote
(``nominal_std``, ``interest_pose``, ``step_count``). The composition transforms
(:class:`~torchrl_residual.transforms.PoseComposition`, :class:`~torchrl_residual.transforms.ResidualAction`)
read them at time ``t`` in their inverse.

Gates are stateless: alpha and beta are recomputed from the current observation on every reset and step,
so partial resets need no bookkeeping, and they are declared as observations only (not as state): like
``nominal_pose``, they reach a composition inside a batched env's worker through the worker's own data.

Each gate checks its arguments in ``__init__`` and raises ``ValueError("<argument>: expected ..., got ...")``,
so that a caller (e.g. a config loader) can prefix where the argument came from.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite

from ._base import StateWriter, check_spec_key, require_key

__all__ = ["Gate", "AlwaysOnGate", "NominalOnlyGate", "VarianceGate"]
__all__ += ["DistanceGate", "TimeGate", "DelayedGate"]


def _expect(ok: bool, argument: str, expected: str, value) -> None:
    """Raise ``ValueError("<argument>: expected <expected>, got <value>")`` unless ``ok``."""
    if not ok:
        raise ValueError(f"{argument}: expected {expected}, got {value!r}")


class Gate(StateWriter):
    """Base of the gates: writes ``alpha_key`` and ``beta_key`` ``[*B, 1]`` float32 in [0, 1].

    Subclasses implement :meth:`gate`, mapping the tensordict to ``(alpha, beta)``, each ``[*B, 1]``.
    Every gate takes the keys it writes as its last two arguments, ``alpha_key`` and ``beta_key``.
    """

    def __init__(self, in_keys: Sequence[str] = (), alpha_key: str = "alpha", beta_key: str = "beta"):
        super().__init__(in_keys=list(in_keys), out_keys=[alpha_key, beta_key])
        self.alpha_key, self.beta_key = alpha_key, beta_key

    def gate(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def _write(self, tensordict: TensorDictBase) -> TensorDictBase:
        alpha, beta = self.gate(tensordict)
        shape = (*tensordict.batch_size, 1)
        for key, value in ((self.alpha_key, alpha), (self.beta_key, beta)):
            if value.dtype != torch.float32:
                value = value.to(torch.float32)
            tensordict.set(key, value if value.shape == shape else value.expand(shape))
        return tensordict

    def _new_specs(self, shape, device):
        return {
            key: Bounded(0.0, 1.0, shape=(*shape, 1), dtype=torch.float32, device=device)
            for key in (self.alpha_key, self.beta_key)
        }

    def _check_in_spec(self, observation_spec: Composite) -> None:
        """Spec-time check of the keys the gate reads (override to add shape checks)."""
        for key in self.in_keys:
            check_spec_key(observation_spec, key, type(self).__name__)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        self._check_in_spec(observation_spec)
        return super().transform_observation_spec(observation_spec)

    def _constant(self, tensordict: TensorDictBase, value: float) -> torch.Tensor:
        return torch.full((*tensordict.batch_size, 1), value, dtype=torch.float32, device=tensordict.device)

    def _read(self, tensordict: TensorDictBase, key: str) -> torch.Tensor:
        return require_key(tensordict, key, type(self).__name__)

    def extra_repr(self) -> str:
        return ""

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.extra_repr()})"


class AlwaysOnGate(Gate):
    r"""Plain residual RL: :math:`\alpha = \beta = 1` (Silver et al. 2018, "Residual policy learning").

    Examples:
        >>> from tensordict import TensorDict
        >>> AlwaysOnGate()(TensorDict(batch_size=[2]))["beta"].squeeze(-1).tolist()
        [1.0, 1.0]
    """

    def gate(self, tensordict):
        one = self._constant(tensordict, 1.0)
        return one, one


class NominalOnlyGate(Gate):
    r"""The nominal baseline: :math:`\alpha = 1, \beta = 0`, the residual is ignored.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = NominalOnlyGate()(TensorDict(batch_size=[2]))
        >>> td["alpha"].squeeze(-1).tolist(), td["beta"].squeeze(-1).tolist()
        ([1.0, 1.0], [0.0, 0.0])
    """

    def gate(self, tensordict):
        return self._constant(tensordict, 1.0), self._constant(tensordict, 0.0)


class VarianceGate(Gate):
    r"""Variance-based adaptation, Eq. (1) of the paper (ours in Sec. III-E).

    .. math::
        \alpha = 1, \qquad \beta(t) = 1 \text{ if } \min_i \sigma_i(t) \le \varepsilon \text{ else } 0,

    with :math:`\sigma_i(t)` the standard deviation of dimension ``i`` of the original (unconditioned)
    ProMP at the current phase, read from ``std_key`` (written by
    :class:`~torchrl_residual.transforms.ProMPNominal`).

    Args:
        eps: the threshold :math:`\varepsilon` in the units of ``std_key`` (metres), ``> 0``.
        std_key: key of the ``[*B, D]`` standard deviations.

    Raises:
        ValueError: if ``eps <= 0``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> gate = VarianceGate(eps=0.01)  # 1 cm
        >>> std = torch.tensor([[0.05, 0.02, 0.03], [0.05, 0.008, 0.03]])  # the second: 8 mm along y
        >>> gate(TensorDict(nominal_std=std, batch_size=[2]))["beta"].squeeze(-1).tolist()
        [0.0, 1.0]
    """

    def __init__(
        self, eps: float, std_key: str = "nominal_std", alpha_key: str = "alpha", beta_key: str = "beta"
    ):
        _expect(eps > 0, "eps", "> 0", eps)
        super().__init__([std_key], alpha_key, beta_key)
        self.eps, self.std_key = float(eps), std_key
        self.register_buffer("eps_tensor", torch.tensor([self.eps]), persistent=False)

    def gate(self, tensordict):
        std = self._read(tensordict, self.std_key)  # [*B, D]
        eps = self.eps_tensor if self.eps_tensor.dtype == std.dtype else self.eps_tensor.to(std.dtype)
        beta = (std.amin(-1, keepdim=True) <= eps).to(torch.float32)  # [*B, 1]
        return torch.ones_like(beta), beta

    def extra_repr(self):
        return f"eps={self.eps}, std_key={self.std_key!r}"


class DistanceGate(Gate):
    r"""Distance-based adaptation (Shi et al. 2021; Lee et al. 2020), as the paper describes it.

    .. math::
        (\alpha, \beta) = (0, 1) \text{ if } \|p - p_\text{goal}\| < d \text{ else } (1, 0):

    near the goal the residual acts alone, elsewhere only the nominal.

    Args:
        threshold: the radius :math:`d` (m), ``> 0``.
        goal: goal position (m) in the frame of ``pose_key``; the goal pose of the interest object in the
            target frame is the identity, so the default is the origin.
        pose_key: key of the ``[*B, 7]`` (or ``[*B, 3]``) pose whose position is compared with the goal.

    Raises:
        ValueError: if ``threshold <= 0`` or ``goal`` is not 3 numbers.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> position = torch.tensor([[0.01, 0.0, 0.0], [0.1, 0.0, 0.0]])
        >>> td = DistanceGate(threshold=0.02)(TensorDict(interest_pose=position, batch_size=[2]))
        >>> td["alpha"].squeeze(-1).tolist(), td["beta"].squeeze(-1).tolist()
        ([0.0, 1.0], [1.0, 0.0])
    """

    def __init__(
        self,
        threshold: float,
        goal: Sequence[float] = (0.0, 0.0, 0.0),
        pose_key: str = "interest_pose",
        alpha_key: str = "alpha",
        beta_key: str = "beta",
    ):
        _expect(threshold > 0, "threshold", "> 0 (metres)", threshold)
        goal_tensor = torch.as_tensor(goal, dtype=torch.float32)
        _expect(goal_tensor.shape == (3,), "goal", "a position of 3 numbers", goal)
        super().__init__([pose_key], alpha_key, beta_key)
        self.threshold, self.pose_key = float(threshold), pose_key
        self.register_buffer("goal", goal_tensor)

    def _check_in_spec(self, observation_spec):
        leaf = check_spec_key(observation_spec, self.pose_key, "DistanceGate")
        if leaf.shape[-1] not in (3, 7):
            raise ValueError(
                f"DistanceGate: {self.pose_key!r} must be [*B, 7] or [*B, 3], got {tuple(leaf.shape)}"
            )

    def gate(self, tensordict):
        pos = self._read(tensordict, self.pose_key)[..., :3]  # [*B, 3]
        dist = (pos - self.goal.to(pos)).norm(dim=-1, keepdim=True)  # [*B, 1]
        beta = (dist < self.threshold).to(torch.float32)
        return 1.0 - beta, beta

    def extra_repr(self):
        return f"threshold={self.threshold}, goal={self.goal.tolist()}, pose_key={self.pose_key!r}"


class TimeGate(Gate):
    r"""Time-based weighting as the paper describes Kulkarni et al. 2021.

    .. math::
        \beta(t) = \max\left(0, \frac{T - t}{T}\right), \qquad \alpha(t) = 1 - \beta(t),

    with :math:`T` = ``settling_steps`` (the settling time of the nominal controller, in policy steps) and
    :math:`t` = ``step_count``. This is exactly the formula as printed in the paper; note that, as printed,
    beta *decreases* from 1 at ``t = 0`` to 0 at ``t >= T`` (the residual fades out while the nominal fades
    in), although the accompanying text says the learned policy acts once the nominal has settled.

    Args:
        settling_steps: :math:`T`, ``> 0``.
        step_count_key: key of the ``[*B, 1]`` step counter.

    Raises:
        ValueError: if ``settling_steps <= 0``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> t = torch.tensor([[0], [5], [20]])
        >>> TimeGate(settling_steps=10)(TensorDict(step_count=t, batch_size=[3]))["beta"].squeeze(-1).tolist()
        [1.0, 0.5, 0.0]
    """

    def __init__(self, settling_steps: int, step_count_key="step_count", alpha_key="alpha", beta_key="beta"):
        _expect(settling_steps > 0, "settling_steps", "> 0", settling_steps)
        super().__init__([step_count_key], alpha_key, beta_key)
        self.settling_steps, self.step_count_key = settling_steps, step_count_key

    def gate(self, tensordict):
        T = float(self.settling_steps)
        beta = ((T - self._read(tensordict, self.step_count_key).float()) / T).clamp_min(0.0)  # [*B, 1]
        return 1.0 - beta, beta

    def extra_repr(self):
        return f"settling_steps={self.settling_steps}, step_count_key={self.step_count_key!r}"


class DelayedGate(Gate):
    r"""Delayed residual (Davchev et al. 2022): the nominal runs alone for a fixed time first.

    .. math::
        \alpha = 1, \qquad \beta(t) = 1 \text{ if } t \ge t_0 \text{ else } 0,

    with :math:`t_0` = ``start_step`` and :math:`t` = ``step_count``.

    Args:
        start_step: :math:`t_0`, the first policy step at which the residual acts, ``>= 0``.
        step_count_key: key of the ``[*B, 1]`` step counter.

    Raises:
        ValueError: if ``start_step < 0``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> gate = DelayedGate(start_step=40)
        >>> td = gate(TensorDict(step_count=torch.tensor([[0], [39], [40]]), batch_size=[3]))
        >>> td["alpha"].squeeze(-1).tolist(), td["beta"].squeeze(-1).tolist()
        ([1.0, 1.0, 1.0], [0.0, 0.0, 1.0])
    """

    def __init__(self, start_step: int, step_count_key="step_count", alpha_key="alpha", beta_key="beta"):
        _expect(start_step >= 0, "start_step", ">= 0", start_step)
        super().__init__([step_count_key], alpha_key, beta_key)
        self.start_step, self.step_count_key = start_step, step_count_key

    def gate(self, tensordict):
        beta = (self._read(tensordict, self.step_count_key) >= self.start_step).to(torch.float32)  # [*B, 1]
        return torch.ones_like(beta), beta

    def extra_repr(self):
        return f"start_step={self.start_step}, step_count_key={self.step_count_key!r}"
