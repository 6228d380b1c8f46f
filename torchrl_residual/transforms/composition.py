"""Composition of the nominal and the residual action, Sec. III-E/III-F of the paper.

Inverse-only TorchRL transforms: the agent acts with a residual in [-1, 1] under ``"action"``; the inverse
reads the nominal and the adaptation parameters ``alpha``/``beta`` of time ``t`` from the tensordict and
sends the composed action to the env. ``in_keys_inv == out_keys_inv == ["action"]``, so rollouts and the
replay buffer keep the agent's residual under ``"action"`` (what ``SACLoss`` trains on) while the env's
action is recorded under ``record_key`` (``"env_action"``) for logging.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

from ..geometry import hamilton_signs, quat_slerp
from ._base import check_spec_key, require_key

__all__ = ["PoseComposition", "ResidualAction"]

# |q| in [1 - 1e-3, 1 + 1e-3], checked on the squared norm
_UNIT_SQ_LOW, _UNIT_SQ_HIGH = (1.0 - 1e-3) ** 2, (1.0 + 1e-3) ** 2


def _sq_norm(values: list[float]) -> float:
    return sum(v * v for v in values)


def _limits(value: float | Sequence[float], name: str, owner: str) -> torch.Tensor:
    limit = torch.as_tensor(value, dtype=torch.float32)
    if limit.ndim == 0:
        limit = limit.expand(3).clone()
    if limit.shape != (3,) or not bool((limit > 0).all()) or not bool(torch.isfinite(limit).all()):
        raise ValueError(f"{owner}: {name} must be a positive number or 3 positive numbers, got {value!r}")
    return limit


class _InverseComposition(Transform):
    """Common part: the policy-side action spec, env bounds, recording the env action, key checks."""

    _env_dim: int | None = None

    def __init__(self, action_key: str, record_key: str | None, alpha_key: str | None, beta_key: str | None):
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.action_key, self.record_key = action_key, record_key
        self.alpha_key, self.beta_key = alpha_key, beta_key
        self._low = self._high = None
        self._cast_bounds: tuple[torch.Tensor, torch.Tensor] | None = None
        self._consts_cache = None  # per-step constants of the subclass, rebuilt when the bounds change

    # -- specs ------------------------------------------------------------------------------------------
    def _policy_dim(self, env_leaf) -> int:
        raise NotImplementedError

    def _check_env_leaf(self, env_leaf) -> None:
        pass

    def transform_action_spec(self, action_spec: Composite) -> Composite:
        env_leaf = action_spec[self.action_key]
        self._check_env_leaf(env_leaf)
        space = getattr(env_leaf, "space", None)
        if space is not None and hasattr(space, "low"):
            self._low, self._high = space.low.clone(), space.high.clone()
            self._cast_bounds = self._consts_cache = None
        action_spec[self.action_key] = Bounded(
            -1.0,
            1.0,
            shape=(*env_leaf.shape[:-1], self._policy_dim(env_leaf)),
            dtype=env_leaf.dtype,
            device=env_leaf.device,
        )
        return action_spec

    def _check_obs_spec(self, observation_spec: Composite) -> None:
        name = type(self).__name__
        for key in (self.alpha_key, self.beta_key):
            if key is not None:
                check_spec_key(observation_spec, key, name, 1)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        self._check_obs_spec(observation_spec)
        if self.record_key is not None:
            env_leaf = self.parent.full_action_spec[self.action_key] if self.parent is not None else None
            dim = env_leaf.shape[-1] if env_leaf is not None else self._env_dim
            observation_spec[self.record_key] = Unbounded(
                shape=(*observation_spec.shape, dim), dtype=torch.float32, device=observation_spec.device
            )
        return observation_spec

    def _bounds(self, like: torch.Tensor | None = None):
        """The env action's ``(low, high)`` (``None`` if unbounded), cast like ``like`` and cached."""
        if self._low is None and self.parent is not None:
            leaf = self.parent.full_action_spec[self.action_key]
            space = getattr(leaf, "space", None)
            if space is not None and hasattr(space, "low"):
                self._low, self._high = space.low.clone(), space.high.clone()
        if like is None or self._low is None:
            return self._low, self._high
        cast = self._cast_bounds
        if cast is None or cast[0].dtype != like.dtype or cast[0].device != like.device:
            cast = self._cast_bounds = (self._low.to(like), self._high.to(like))
        return cast

    def _gate(self, tensordict: TensorDictBase, shape) -> tuple[torch.Tensor, torch.Tensor]:
        name = type(self).__name__
        if self.alpha_key is None or self.beta_key is None:
            one = torch.ones((*shape, 1), dtype=torch.float32, device=tensordict.device)
        alpha = one if self.alpha_key is None else require_key(tensordict, self.alpha_key, name, 1)
        beta = one if self.beta_key is None else require_key(tensordict, self.beta_key, name, 1)
        return alpha, beta

    # -- forward path: only the record -------------------------------------------------------------------
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.record_key is not None:  # tensordict is what the base env received (post-inverse)
            next_tensordict.set(self.record_key, tensordict.get(self.action_key).to(torch.float32))
        return next_tensordict

    def _reset_record(self, tensordict_reset: TensorDictBase) -> torch.Tensor:
        raise NotImplementedError

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if self.record_key is not None:
            tensordict_reset.set(self.record_key, self._reset_record(tensordict_reset).to(torch.float32))
        return tensordict_reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        residual = require_key(tensordict, self.action_key, type(self).__name__)
        return tensordict.set(self.action_key, self.compose(tensordict, residual))

    def compose(self, tensordict: TensorDictBase, residual: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError


class PoseComposition(_InverseComposition):
    r"""Composes the agent's 6-D residual with the nominal pose into the env's desired pose (Sec. III-F).

    With the current end-effector pose :math:`c`, the nominal :math:`n` and the residual
    :math:`r \in [-1, 1]^6` scaled to :math:`\Delta p = r_{1:3} \odot \Delta p_{max}`,
    :math:`\Delta\nu = r_{4:6} \odot \Delta\nu_{max}` (axis-angle):

    .. math::
        p_{des} = c_p + \alpha (n_p - c_p) + \beta \Delta p, \qquad
        q_{des} = \exp(\beta \Delta\nu) \circ \mathrm{slerp}(c_q, n_q, \alpha).

    At :math:`\alpha = \beta = 1` this is the paper's :math:`p_{des} = p_{nom} + \Delta p`,
    :math:`q_{des} = \Delta q \circ q_{nom}` (world-frame delta rotation); at :math:`\beta = 0` the env
    receives exactly the nominal (if :math:`\alpha = 1`); at :math:`\alpha = 0` the residual acts alone
    around the current pose. The position is clipped to the env's action bounds; quaternions are
    (w, x, y, z).

    The agent-facing action spec is ``Bounded(-1, 1, shape=[*B, 6])``; the env keeps its 7-D pose spec.
    The env action is recorded under ``record_key`` (at reset: the current pose, i.e. "hold").

    A step is a few small tensor operations: the exp map, then ``W(dq) [p, q] + [dp, 0]`` with the
    block-diagonal ``W(dq) = diag(I_3, L(dq))`` (``L``: the quaternion left-multiplication matrix). The
    unit-norm checks and the gate's kind share one host read per step; when every row has the same alpha in
    {0, 1} that end point is used as it is (no lerp), and when beta is also 0 the residual is not composed at
    all (the env receives exactly the interpolant, whatever the residual holds).

    Args:
        max_delta_pos: position limit (m) of the residual, a number or 3 numbers.
        max_delta_rot: rotation limit (rad) of each axis-angle coordinate, a number or 3 numbers.
        current_pose_key: key of the current end-effector pose ``[*B, 7]``.
        nominal_key: key of the nominal pose ``[*B, 7]`` (e.g. from ``ProMPNominal``).
        record_key: where the composed env action is recorded; ``None`` disables it.
        alpha_key, beta_key: keys of the adaptation parameters ``[*B, 1]``; ``None`` means 1.
        check_quaternions: check on every step that the current and nominal quaternions are unit norm
            (read on the host together with the gate's alpha and beta: the numbers themselves for an
            unbatched env, one ``[2, 5]`` reduction for a batch); turn off to skip the read (the step then
            always composes the residual).

    Raises:
        ValueError: on bad limits, an env action that is not ``[*B, 7]``, or missing/mis-shaped keys.
    """

    def __init__(
        self,
        max_delta_pos: float | Sequence[float],
        max_delta_rot: float | Sequence[float],
        current_pose_key: str = "ee_pose",
        nominal_key: str = "nominal_pose",
        record_key: str | None = "env_action",
        alpha_key: str | None = "alpha",
        beta_key: str | None = "beta",
        action_key: str = "action",
        check_quaternions: bool = True,
    ):
        super().__init__(action_key, record_key, alpha_key, beta_key)
        self.register_buffer("max_delta_pos", _limits(max_delta_pos, "max_delta_pos", "PoseComposition"))
        self.register_buffer("max_delta_rot", _limits(max_delta_rot, "max_delta_rot", "PoseComposition"))
        self.current_pose_key, self.nominal_key = current_pose_key, nominal_key
        self.check_quaternions = check_quaternions
        self._env_dim = 7

    def _policy_dim(self, env_leaf):
        return 6

    def _check_env_leaf(self, env_leaf):
        if env_leaf.shape[-1:] != (7,):
            raise ValueError(
                f"PoseComposition: the env action {self.action_key!r} must be a pose of shape [*B, 7], "
                f"got spec shape {tuple(env_leaf.shape)}"
            )

    def _check_obs_spec(self, observation_spec):
        super()._check_obs_spec(observation_spec)
        for key in (self.current_pose_key, self.nominal_key):
            check_spec_key(observation_spec, key, "PoseComposition", 7)

    def _reset_record(self, tensordict_reset):
        return require_key(tensordict_reset, self.current_pose_key, "PoseComposition", 7)

    def compose(self, tensordict: TensorDictBase, residual: torch.Tensor) -> torch.Tensor:
        if residual.shape[-1:] != (6,):
            raise ValueError(
                f"PoseComposition: residual {self.action_key!r} must be [*B, 6], got {tuple(residual.shape)}"
            )
        current = require_key(tensordict, self.current_pose_key, "PoseComposition", 7)  # [*B, 7]
        nominal = require_key(tensordict, self.nominal_key, "PoseComposition", 7)  # [*B, 7]
        alpha, beta = self._gate(tensordict, residual.shape[:-1])  # [*B, 1] each
        out_dtype, dtype = residual.dtype, current.dtype
        nominal, alpha, beta, residual = (
            x if x.dtype == dtype else x.to(dtype) for x in (nominal, alpha, beta, residual)
        )
        consts = self._constants(current)
        exact_gate, alpha_all, beta_all = self._check(current, nominal, alpha, beta, consts)
        # torch.lerp is exact at the end points: alpha = 1 gives the nominal, alpha = 0 the current pose,
        # so for the gates' usual alpha in {0, 1} its quaternion part is exactly c_q or n_q
        if alpha_all == 1.0 or alpha_all == 0.0:  # one end point for every row: that pose itself
            interp = nominal if alpha_all == 1.0 else current  # [*B, 7]
        else:
            interp = torch.lerp(current, nominal, alpha)  # [*B, 7]
        if not exact_gate:  # slerp only when a gate interpolates (e.g. TimeGate); alpha is clamped to [0, 1]
            c_q, n_q = current[..., 3:], nominal[..., 3:]
            frac = torch.minimum(alpha, 1.0 - alpha)  # > 0 inside (0, 1)
            q_interp = torch.where(alpha >= 1.0, n_q, c_q)
            q_interp = torch.where(frac > 0, quat_slerp(c_q, n_q, alpha.clamp(0.0, 1.0)), q_interp)
            interp = torch.cat([interp[..., :3], q_interp], -1)  # [*B, 7]
        elif beta_all == 0.0:  # the residual does not act: the env gets exactly the interpolant
            if consts.low is not None:
                out = torch.clamp(interp, consts.low, consts.high)
            else:
                out = interp.clone() if interp is current or interp is nominal else interp
            return out if out.dtype == out_dtype else out.to(out_dtype)
        # [dp, dnu / 2] = beta * clip(r) * [dp_max, dnu_max / 2]: the half angle feeds the exp map directly
        scale = consts.max_delta_half if beta_all == 1.0 else beta * consts.max_delta_half
        delta = torch.clamp(residual, consts.minus_one, consts.one) * scale  # [*B, 6]
        # exp(beta dnu) = [cos(|h|), sinc(|h| / pi) h] with h = beta dnu / 2 (geometry.axis_angle_to_quat)
        half = delta[..., 3:]  # [*B, 3]
        angle = torch.linalg.vector_norm(half, dim=-1, keepdim=True)  # [*B, 1]
        dq = torch.cat([torch.cos(angle), torch.sinc(angle * consts.inv_pi) * half], -1)  # [*B, 4]
        # [p + dp, exp(beta dnu) ∘ q] for interp = [p, q] is W(dq) interp + [dp, 0], with the block-diagonal
        # W(dq) = diag(I_3, L(dq)) and L(dq) the left-multiplication matrix of dq (geometry.hamilton_signs)
        if interp.ndim == 1:
            w = torch.addmv(consts.w_offset, consts.w_map, dq).view(7, 7)  # [7, 7]
            out = torch.addmv(torch.mv(consts.pad, delta), w, interp)  # [7]
        else:
            w = torch.addmm(consts.w_offset, dq.reshape(-1, 4), consts.w_map.T)  # [prod B, 49]
            w = w.view(*dq.shape[:-1], 7, 7)  # [*B, 7, 7]
            out = (w @ interp.unsqueeze(-1)).squeeze(-1) + delta @ consts.pad.T  # [*B, 7]
        if consts.low is not None:  # position clipped to the env's bounds; the quaternion's are +-inf
            out = torch.clamp(out, consts.low, consts.high)
        return out if out.dtype == out_dtype else out.to(out_dtype)

    def _check(
        self,
        current: torch.Tensor,
        nominal: torch.Tensor,
        alpha: torch.Tensor,
        beta: torch.Tensor,
        consts: _PoseConstants,
    ) -> tuple[bool, float | None, float | None]:
        """The unit-norm checks and the gate's kind in one host read: ``(exact_gate, alpha_all, beta_all)``.

        ``exact_gate``: every alpha is 0 or 1 (``alpha (alpha - 1) == 0``; < 0 inside (0, 1), > 0 outside
        [0, 1], NaN for NaN). ``alpha_all``/``beta_all``: the value every row shares, else ``None``. An
        unbatched env's 16 numbers are checked on the host; batched rows reduce to one ``[2, 5]`` read.
        Without ``check_quaternions`` nothing is read but ``exact_gate``.
        """
        if not self.check_quaternions:
            return not bool((alpha * (alpha - consts.one)).any()), None, None
        if current.ndim == 1:  # unbatched: the numbers themselves
            a, b = alpha.tolist()[0], beta.tolist()[0]
            low = high = [_sq_norm(current.tolist()[3:]), _sq_norm(nominal.tolist()[3:]), a * (a - 1.0), a, b]
        else:  # per row [|c_q|^2, |n_q|^2, alpha (alpha - 1), alpha, beta]: one product, one matrix product
            stacked = torch.cat([current, nominal, alpha, beta], -1)  # [*B, 16]
            features = torch.cat([stacked * (stacked - consts.alpha_one), stacked], -1)  # [*B, 32]
            low, high = torch.aminmax((features @ consts.stats).reshape(-1, 5), dim=0)  # NaN propagates
            low, high = low.tolist(), high.tolist()
        for i, key in enumerate((self.current_pose_key, self.nominal_key)):
            if not (low[i] >= _UNIT_SQ_LOW and high[i] <= _UNIT_SQ_HIGH):  # NaN and Inf fail too
                norms = torch.linalg.vector_norm((current, nominal)[i][..., 3:], dim=-1).tolist()
                raise ValueError(f"PoseComposition: {key!r} has a non-unit quaternion (norms {norms})")
        uniform = [lo if lo == hi else None for lo, hi in zip(low[3:], high[3:])]
        return low[2] == 0.0 and high[2] == 0.0, uniform[0], uniform[1]

    def _constants(self, like: torch.Tensor) -> _PoseConstants:
        """The per-step constants in ``like``'s dtype and device (cached: limits and bounds are fixed)."""
        cache = self._consts_cache
        if cache is None or cache.one.dtype != like.dtype or cache.one.device != like.device:
            cache = _PoseConstants.build(self, like)
            if cache.low is not None or self.parent is not None:  # standalone: the bounds may come later
                self._consts_cache = cache
        return cache


class _PoseConstants(NamedTuple):
    one: torch.Tensor  # [1]
    minus_one: torch.Tensor  # [1]
    inv_pi: torch.Tensor  # [1]
    max_delta_half: torch.Tensor  # [6]: [dp_max, dnu_max / 2]
    w_offset: torch.Tensor  # [49]: diag(I_3, 0) flattened
    w_map: torch.Tensor  # [49, 4]: dq -> diag(0, L(dq)) flattened
    pad: torch.Tensor  # [7, 6]: delta -> [dp, 0]
    alpha_one: torch.Tensor  # [16]: 1 at alpha's place in [current, nominal, alpha, beta]
    stats: torch.Tensor  # [32, 5]: |c_q|^2, |n_q|^2, alpha (alpha - 1), alpha, beta from the features
    low: torch.Tensor | None  # [*Bs, 7]: env position bounds, -inf for the quaternion
    high: torch.Tensor | None

    @classmethod
    def build(cls, comp: PoseComposition, like: torch.Tensor) -> _PoseConstants:
        kw = {"dtype": like.dtype, "device": like.device}
        half = torch.cat([comp.max_delta_pos, 0.5 * comp.max_delta_rot]).to(**kw)
        w_offset = torch.zeros(7, 7, **kw)
        w_offset[:3, :3] = torch.eye(3, **kw)
        # (a ∘ b)_k = sum_ij a_i b_j H[i, j, k], so L(a)[k, j] = sum_i a_i H[i, j, k]
        signs = hamilton_signs().reshape(4, 4, 4).to(**kw)  # [i, j, k]
        w_map = torch.zeros(7, 7, 4, **kw)
        w_map[3:, 3:] = signs.permute(2, 1, 0)  # [k, j, i]
        pad = torch.zeros(7, 6, **kw)
        pad[:3, :3] = torch.eye(3, **kw)
        alpha_one = torch.zeros(16, **kw)
        alpha_one[14] = 1.0
        stats = torch.zeros(32, 5, **kw)  # rows: [x (x - alpha_one), x] for x = [c, n, alpha, beta]
        stats[3:7, 0] = stats[10:14, 1] = stats[14, 2] = stats[16 + 14, 3] = stats[16 + 15, 4] = 1.0
        low, high = comp._bounds(like)
        if low is not None:
            inf = torch.full((*low.shape[:-1], 4), torch.inf, **kw)
            low, high = torch.cat([low[..., :3], -inf], -1), torch.cat([high[..., :3], inf], -1)
        one = torch.ones(1, **kw)
        inv_pi = torch.full((1,), 1.0 / math.pi, **kw)
        w_offset, w_map = w_offset.reshape(49), w_map.reshape(49, 4)
        return cls(one, -one, inv_pi, half, w_offset, w_map, pad, alpha_one, stats, low, high)


class ResidualAction(_InverseComposition):
    r"""Gated residual for any continuous action vector (Silver et al. 2018, with the paper's alpha/beta).

    .. math::
        a = \mathrm{clip}\left(\alpha\, a_{nom} + \beta\, s\, a_{res}\right)

    with the agent's residual :math:`a_{res} \in [-1, 1]^d` (policy-side spec ``Bounded(-1, 1)`` of the
    env action's shape), the nominal :math:`a_{nom}` read from ``nominal_key`` (e.g. written by
    :class:`~torchrl_residual.transforms.NominalPolicy`) and the clip to the env's action bounds.

    ``alpha_key``/``beta_key`` name the gate outputs and are required by default (a missing key raises
    ``ValueError``); pass ``None`` for either to use a constant 1 (no gate in the stack: plain residual RL).

    Args:
        nominal_key: key of the nominal action, the env action's shape.
        scale: scale :math:`s` of the residual (a number or one per action dimension), ``> 0``.
        record_key: where the composed env action is recorded (at reset: the nominal); ``None`` disables it.
    """

    def __init__(
        self,
        nominal_key: str = "nominal_action",
        scale: float | Sequence[float] = 1.0,
        alpha_key: str | None = "alpha",
        beta_key: str | None = "beta",
        record_key: str | None = "env_action",
        action_key: str = "action",
    ):
        super().__init__(action_key, record_key, alpha_key, beta_key)
        scale = torch.as_tensor(scale, dtype=torch.float32)
        if not bool((scale > 0).all()):
            raise ValueError(f"ResidualAction: scale must be > 0, got {scale.tolist()}")
        self.register_buffer("scale", scale)
        self.nominal_key = nominal_key

    def _policy_dim(self, env_leaf):
        return env_leaf.shape[-1]

    def _check_env_leaf(self, env_leaf):
        if self.scale.ndim and self.scale.shape[-1] not in (1, env_leaf.shape[-1]):
            raise ValueError(
                f"ResidualAction: scale has {self.scale.shape[-1]} entries but the env action "
                f"{self.action_key!r} has shape {tuple(env_leaf.shape)}"
            )

    def _check_obs_spec(self, observation_spec):
        super()._check_obs_spec(observation_spec)
        leaf = check_spec_key(observation_spec, self.nominal_key, "ResidualAction")
        env_leaf = self.parent.full_action_spec[self.action_key] if self.parent is not None else None
        if env_leaf is not None and leaf.shape[-1:] != env_leaf.shape[-1:]:
            raise ValueError(
                f"ResidualAction: nominal {self.nominal_key!r} has shape {tuple(leaf.shape)} "
                f"but the env action "
                f"{self.action_key!r} has shape {tuple(env_leaf.shape)}"
            )

    def _reset_record(self, tensordict_reset):
        return require_key(tensordict_reset, self.nominal_key, "ResidualAction")

    def compose(self, tensordict: TensorDictBase, residual: torch.Tensor) -> torch.Tensor:
        nominal = require_key(tensordict, self.nominal_key, "ResidualAction")
        if nominal.shape != residual.shape:
            raise ValueError(
                f"ResidualAction: nominal {self.nominal_key!r} has shape {tuple(nominal.shape)} "
                f"but the residual "
                f"{self.action_key!r} has shape {tuple(residual.shape)}"
            )
        alpha, beta = self._gate(tensordict, residual.shape[:-1])
        dtype = residual.dtype
        action = alpha.to(dtype) * nominal.to(dtype) + beta.to(dtype) * self.scale.to(dtype) * residual.clamp(
            -1, 1
        )
        low, high = self._bounds()
        if low is not None:
            action = torch.maximum(torch.minimum(action, high.to(action)), low.to(action))
        return action
