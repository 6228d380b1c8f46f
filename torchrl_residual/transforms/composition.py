"""Composition of the nominal and the residual action, Sec. III-E/III-F of the paper.

Inverse-only TorchRL transforms: the agent acts with a residual in [-1, 1] under ``"action"``; the inverse
reads the nominal and the adaptation parameters ``alpha``/``beta`` of time ``t`` from the tensordict and
sends the composed action to the env. ``in_keys_inv == out_keys_inv == ["action"]``, so rollouts and the
replay buffer keep the agent's residual under ``"action"`` (what ``SACLoss`` trains on) while the env's
action is recorded under ``record_key`` (``"env_action"``) for logging.
"""

from __future__ import annotations

import array
import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

from ..geometry import quat_exp, quat_multiply, quat_slerp
from ._base import InverseComposition, as_like, check_spec_key, require_key

__all__ = ["PoseComposition", "ResidualAction"]

_BUFFER_CODES = {torch.float32: "f", torch.float64: "d"}

UNIT_TOLERANCE = 1e-3
"""A quaternion counts as unit when its norm lies in ``[1 - UNIT_TOLERANCE, 1 + UNIT_TOLERANCE]``."""


def _limits(value: float | Sequence[float], name: str) -> torch.Tensor:
    limit = torch.as_tensor(value, dtype=torch.float32)
    if limit.ndim == 0:
        limit = limit.expand(3).clone()
    if limit.shape != (3,) or not bool((limit > 0).all()) or not bool(torch.isfinite(limit).all()):
        raise ValueError(f"{name}: expected a positive number or 3 positive numbers, got {value!r}")
    return limit


def _non_unit(key: str, norms: str) -> ValueError:
    return ValueError(
        f"PoseComposition: {key!r} has a non-unit quaternion ({norms}, tolerance {UNIT_TOLERANCE}); "
        "normalise it where it is written"
    )


def _split(pose: list[float]) -> tuple[list[float], list[float]]:
    return pose[:3], pose[3:]


def _as_tensor(values: list[float], like: torch.Tensor) -> torch.Tensor:
    """``values`` as a 1-D tensor in ``like``'s dtype and device (through a buffer: a third of the time of
    ``torch.tensor(values)`` for a few floats)."""
    if like.dtype not in _BUFFER_CODES:
        return torch.tensor(values, dtype=like.dtype, device=like.device)
    tensor = torch.frombuffer(array.array(_BUFFER_CODES[like.dtype], values), dtype=like.dtype)
    return tensor if like.device.type == "cpu" else tensor.to(like.device)


def _lerp(start: float, end: float, weight: float) -> float:
    """``torch.lerp`` on floats: exact at ``weight`` 0 and 1."""
    return start + weight * (end - start) if weight < 0.5 else end - (end - start) * (1.0 - weight)


def _hamilton(a: list[float], b: list[float]) -> list[float]:
    """The Hamilton product ``a ∘ b`` of (w, x, y, z) quaternions as floats (``geometry.quat_multiply``)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return [
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ]


def _slerp(q1: list[float], q2: list[float], t: float) -> list[float]:
    """``geometry.quat_slerp`` on floats, for ``0 < t < 1``."""
    dot = sum(x * y for x, y in zip(q1, q2))
    if dot < 0.0:
        q2, dot = [-x for x in q2], -dot
    theta = math.acos(min(dot, 1.0))
    sin_theta = math.sin(theta)
    if sin_theta < 1e-6:
        w1, w2 = 1.0 - t, t
    else:
        w1, w2 = math.sin((1.0 - t) * theta) / sin_theta, math.sin(t * theta) / sin_theta
    q = [w1 * x + w2 * y for x, y in zip(q1, q2)]
    norm = math.sqrt(sum(x * x for x in q))
    return [x / norm for x in q]


def gated_slerp(c_q: torch.Tensor, n_q: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    r"""The orientation of the gate's interpolant, :math:`\mathrm{slerp}(c_q, n_q, \alpha)`, ``[*B, 4]``.

    ``alpha [*B, 1]`` is clamped to [0, 1], and the end points are exact: :math:`c_q` itself where
    :math:`\alpha \le 0`, :math:`n_q` itself where :math:`\alpha \ge 1` (the slerp would return them up to
    sign and rounding). The slerp is computed only when some row lies strictly inside (0, 1): most gates
    (all but ``TimeGate``) give alpha in {0, 1}, and the slerp is most of a step's cost.
    """
    end = torch.where(alpha >= 1.0, n_q, c_q)  # [*B, 4]
    inside = (alpha > 0.0) & (alpha < 1.0)  # [*B, 1]
    if not bool(inside.any()):
        return end
    return torch.where(inside, quat_slerp(c_q, n_q, alpha.clamp(0.0, 1.0)), end)


class PoseComposition(InverseComposition):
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
    around the current pose. The residual is clipped to [-1, 1] and the position to the env's action bounds;
    alpha is clamped to [0, 1] in the slerp (see :func:`gated_slerp`); quaternions are (w, x, y, z).

    The agent-facing action spec is ``Bounded(-1, 1, shape=[*B, 6])``; the env keeps its 7-D pose spec.
    The env action is recorded under ``record_key`` (at reset: the current pose, i.e. "hold").

    Args:
        max_delta_pos: position limit :math:`\Delta p_{max}` (m) of the residual, a number or 3 numbers.
        max_delta_rot: rotation limit :math:`\Delta\nu_{max}` (rad) of each axis-angle coordinate, a number
            or 3 numbers.
        current_pose_key: key of the current end-effector pose ``[*B, 7]``.
        nominal_key: key of the nominal pose ``[*B, 7]`` (e.g. from ``ProMPNominal``).
        record_key: where the composed env action is recorded; ``None`` disables it.
        alpha_key, beta_key: keys of the adaptation parameters ``[*B, 1]``; ``None`` means 1.
        action_key: the action key, the agent's residual before the inverse and the env's pose after it.
        check_quaternions: check on every step that the current and nominal quaternions are unit norm
            (one host read per step); turn off to skip the read.

    Raises:
        ValueError: on bad limits, an env action that is not ``[*B, 7]``, missing or mis-shaped keys, or
            (with ``check_quaternions``) a non-unit quaternion.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> comp = PoseComposition(max_delta_pos=0.01, max_delta_rot=0.1)
        >>> identity = torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
        >>> nominal = identity + torch.tensor([0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
        >>> td = TensorDict(
        ...     ee_pose=identity, nominal_pose=nominal, alpha=torch.ones(1), beta=torch.ones(1),
        ...     action=torch.tensor([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
        ... )
        >>> comp.inv(td)["action"]  # p_nom + 1 cm along x, the nominal orientation
        tensor([0.1100, 0.0000, 0.0000, 1.0000, 0.0000, 0.0000, 0.0000])
        >>> td["beta"] = torch.zeros(1)
        >>> torch.equal(comp.inv(td)["action"], nominal)  # beta = 0: exactly the nominal
        True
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
        self.register_buffer("max_delta_pos", _limits(max_delta_pos, "max_delta_pos"))
        self.register_buffer("max_delta_rot", _limits(max_delta_rot, "max_delta_rot"))
        # [dp_max, dnu_max / 2]: the rotation's half angle is what the quaternion exponential takes
        half_max = torch.cat([self.max_delta_pos, 0.5 * self.max_delta_rot])
        self.register_buffer("max_delta_half", half_max, persistent=False)
        self.current_pose_key, self.nominal_key = current_pose_key, nominal_key
        self.check_quaternions = check_quaternions

    def _policy_dim(self, env_leaf):
        return 6

    def _record_dim(self):
        return 7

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
        c = require_key(tensordict, self.current_pose_key, "PoseComposition", 7)  # [*B, 7]
        n = as_like(require_key(tensordict, self.nominal_key, "PoseComposition", 7), c)  # [*B, 7]
        alpha, beta = self._gate(tensordict, c)  # [*B, 1] each
        if c.ndim == 1 and not (residual.requires_grad or c.requires_grad or n.requires_grad):
            # an unbatched env: one pose, composed on the host (the tensor path keeps autograd)
            return self._compose_one(c, n, alpha, beta, residual)
        alpha_all, beta_all = self._read_step(c, n, alpha, beta)
        # the interpolant [c_p + alpha (n_p - c_p), slerp(c_q, n_q, alpha)]: an end point itself where every
        # row has alpha = 0 (the current pose) or alpha = 1 (the nominal)
        if alpha_all == 1.0 or alpha_all == 0.0:
            interp = n if alpha_all == 1.0 else c  # [*B, 7]
        else:
            p = torch.lerp(c[..., :3], n[..., :3], alpha)  # [*B, 3], exact at alpha = 0 and 1
            interp = torch.cat([p, gated_slerp(c[..., 3:], n[..., 3:], alpha)], -1)  # [*B, 7]
        if beta_all == 0.0:  # the residual does not act: the env receives the interpolant
            return as_like(self._clip(interp.clone() if interp is c or interp is n else interp), residual)
        # [beta dp, beta dnu / 2] with the residual clipped to [-1, 1]
        delta = as_like(residual, c).clamp(-1.0, 1.0) * as_like(self.max_delta_half, c)  # [*B, 6]
        if beta_all != 1.0:
            delta = beta * delta
        # p_des = interp_p + beta dp, q_des = exp(beta dnu) ∘ interp_q, exp(beta dnu) = quat_exp(beta dnu / 2)
        p_des = interp[..., :3] + delta[..., :3]  # [*B, 3]
        q_des = quat_multiply(quat_exp(delta[..., 3:]), interp[..., 3:])  # [*B, 4]
        return as_like(self._clip(torch.cat([p_des, q_des], -1)), residual)  # [*B, 7]

    def _compose_one(self, c, n, alpha, beta, residual) -> torch.Tensor:
        """:meth:`compose` for one pose ``[7]``: the same formulas on its 22 numbers as Python floats.

        An unbatched env steps one pose at a time, where each of the batched path's tensor operations costs
        more than its arithmetic; ``benchmarks/transforms.py`` (``panda_batch_1``) measures the difference.
        The result equals the batched composition of the same row to float32 rounding, and the exact cases
        (beta = 0 with alpha in {0, 1}) stay exact.
        """
        (c_p, c_q), (n_p, n_q) = _split(c.tolist()), _split(n.tolist())
        a, b = alpha.item(), beta.item()
        if self.check_quaternions:
            for key, q in ((self.current_pose_key, c_q), (self.nominal_key, n_q)):
                norm = math.sqrt(sum(x * x for x in q))
                if not abs(norm - 1.0) <= UNIT_TOLERANCE:  # NaN fails
                    raise _non_unit(key, f"norm {norm}")
        # the interpolant: lerp of the positions, slerp of the orientations with alpha clamped to [0, 1]
        p = [_lerp(x, y, a) for x, y in zip(c_p, n_p)]
        q = c_q if a <= 0.0 else n_q if a >= 1.0 else _slerp(c_q, n_q, a)
        if b != 0.0:  # p_des = p + beta dp, q_des = exp(beta dnu) ∘ q
            limits = self.max_delta_half.tolist()  # [dp_max, dnu_max / 2]
            delta = [b * min(max(r, -1.0), 1.0) * m for r, m in zip(residual.tolist(), limits)]
            p = [x + d for x, d in zip(p, delta[:3])]
            h = delta[3:]  # beta dnu / 2
            angle = math.sqrt(sum(x * x for x in h))
            scale = math.sin(angle) / angle if angle > 0.0 else 1.0
            q = _hamilton([math.cos(angle), *(scale * x for x in h)], q)
        return self._clip(_as_tensor([*p, *q], residual))  # [7]

    def _read_step(self, current, nominal, alpha, beta) -> tuple[float | None, float | None]:
        """Check the quaternions and read the gate's kind, in one host read for the whole batch.

        Returns ``(alpha_all, beta_all)``: the value every row shares, ``None`` where rows differ.
        With ``check_quaternions``, raises if a current or nominal quaternion is not unit norm (NaN fails).
        """
        rows = [torch.cat([alpha, beta], -1).reshape(-1, 2).T]  # [2, prod B]
        if self.check_quaternions:  # and the range of |c_q|, |n_q|
            quats = torch.stack([current[..., 3:], nominal[..., 3:]])  # [2, *B, 4]
            rows.append(torch.linalg.vector_norm(quats, dim=-1).reshape(2, -1))  # [2, prod B]
        low, high = torch.stack(torch.aminmax(torch.cat(rows), dim=-1)).tolist()  # NaN propagates
        for i, key in enumerate((self.current_pose_key, self.nominal_key), start=2):
            if self.check_quaternions and not (
                low[i] >= 1.0 - UNIT_TOLERANCE and high[i] <= 1.0 + UNIT_TOLERANCE
            ):
                norms = torch.linalg.vector_norm((current, nominal)[i - 2][..., 3:], dim=-1).tolist()
                raise _non_unit(key, f"norms {norms}")
        return tuple(lo if lo == hi else None for lo, hi in zip(low[:2], high[:2]))

    def _read_bounds(self, env_leaf) -> None:
        super()._read_bounds(env_leaf)
        if self._low is not None:  # the position is bounded, the quaternion is not
            self._low[..., 3:], self._high[..., 3:] = -torch.inf, torch.inf

    def _clip(self, pose: torch.Tensor) -> torch.Tensor:
        """The position clipped to the env's action bounds."""
        low, high = self._bounds(pose)
        return pose if low is None else torch.clamp(pose, low, high)

    def extra_repr(self) -> str:
        return f"max_delta_pos={self.max_delta_pos.tolist()}, max_delta_rot={self.max_delta_rot.tolist()}"


class ResidualAction(InverseComposition):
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
        alpha_key, beta_key: keys of the adaptation parameters ``[*B, 1]``; ``None`` means 1.
        record_key: where the composed env action is recorded (at reset: the nominal); ``None`` disables it.
        action_key: the action key, the agent's residual before the inverse and the env's action after it.

    Raises:
        ValueError: on a scale that is not ``> 0`` or does not match the action, or a nominal of another
            shape than the action.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> comp = ResidualAction(scale=0.5)
        >>> td = TensorDict(
        ...     nominal_action=torch.tensor([0.2, -0.2]), alpha=torch.ones(1), beta=torch.ones(1),
        ...     action=torch.tensor([1.0, 0.5]),
        ... )
        >>> comp.inv(td)["action"]  # a_nom + 0.5 a_res (no env: no bounds to clip to)
        tensor([0.7000, 0.0500])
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
            raise ValueError(f"scale: expected > 0, got {scale.tolist()}")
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
        env_leaf = self._env_leaf()
        if env_leaf is not None and leaf.shape[-1:] != env_leaf.shape[-1:]:
            raise ValueError(
                f"ResidualAction: nominal {self.nominal_key!r} has shape {tuple(leaf.shape)} but the env "
                f"action {self.action_key!r} has shape {tuple(env_leaf.shape)}"
            )

    def _reset_record(self, tensordict_reset):
        return require_key(tensordict_reset, self.nominal_key, "ResidualAction")

    def compose(self, tensordict: TensorDictBase, residual: torch.Tensor) -> torch.Tensor:
        nominal = require_key(tensordict, self.nominal_key, "ResidualAction")
        if nominal.shape != residual.shape:
            raise ValueError(
                f"ResidualAction: nominal {self.nominal_key!r} has shape {tuple(nominal.shape)} but the "
                f"residual {self.action_key!r} has shape {tuple(residual.shape)}"
            )
        alpha, beta = self._gate(tensordict, residual)
        scale = self.scale.to(residual.dtype)
        action = alpha * nominal.to(residual.dtype) + beta * scale * residual.clamp(-1.0, 1.0)
        low, high = self._bounds(action)
        if low is not None:
            action = torch.clamp(action, low, high)
        return action

    def extra_repr(self) -> str:
        return f"nominal_key={self.nominal_key!r}, scale={self.scale.tolist()}"
