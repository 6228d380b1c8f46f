"""Nominal policies as TorchRL transforms: the conditioned object-centric ProMP (Sec. III-D) and any module.

:class:`ProMPNominal` conditions the ProMP on each env's observed initial interest-object position on
reset and writes the nominal end-effector pose at every step; :class:`NominalPolicy` does the same job for
any nominal controller given as a ``TensorDictModule``.
"""

from __future__ import annotations

import math
import warnings
import weakref

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from ..geometry import check_unit_quat, pose_compose
from ._base import StateWriter, caller_stacklevel, check_spec_key, require_key, reset_mask

__all__ = ["ProMPNominal", "NominalPolicy", "chi2_quantile"]

#: The ProMPs whose out-of-distribution warning was issued (a run's training and evaluation envs share one).
_WARNED: weakref.WeakSet = weakref.WeakSet()


def chi2_quantile(confidence: float, dofs: int) -> float:
    """Quantile of the chi-square distribution with ``dofs`` degrees of freedom (bisection on torch's
    regularised incomplete gamma function, float64, absolute error below 1e-9)."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    k = torch.tensor(dofs / 2.0, dtype=torch.float64)
    lo, hi = 0.0, 1.0
    while torch.special.gammainc(k, torch.tensor(hi / 2.0, dtype=torch.float64)) < confidence:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if torch.special.gammainc(k, torch.tensor(mid / 2.0, dtype=torch.float64)) < confidence:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-10:
            break
    return 0.5 * (lo + hi)


class ProMPNominal(StateWriter):
    r"""The paper's nominal: an object-centric ProMP conditioned on the start, mapped to the end-effector.

    On reset, for each env being reset, the ProMP over the interest object's position in the target frame is
    conditioned at :math:`z = 0` on the observed start position :math:`\bar y_0` with covariance
    :math:`\bar\Sigma_0 = \sigma_c^2 I` (Sec. III-B, III-D), and the conditioned weight mean
    :math:`\mu_w^* [*B, D N]` is stored in the tensordict as per-env state (``weights_key``). On every step,
    with the phase :math:`z = \mathrm{clip}(t / T_{nom}, 0, 1)` (``t`` = ``step_count``):

    .. math::
        X_{TI}(z) = \left(\Phi_z^\top \mu_w^*,\ q_{mean}(z)\right), \qquad X_{TE} = X_{TI} X_{IE}

    is written to ``nominal_pose [*B, 7]`` (end-effector in T; :math:`q_{mean}` from the
    ``OrientationMean``, the average orientation of the demonstrations), the standard deviation of the
    *original* (unconditioned) ProMP at :math:`z` to ``nominal_std [*B, D]`` (what the variance gate, Eq. (1),
    reads), and :math:`z` to ``phase [*B, 1]``. On reset it also writes the Mahalanobis distance of the start
    under the unconditioned ProMP at :math:`z = 0`, ``start_mahalanobis [*B, 1]``, and whether it lies in
    the chi-square confidence region with ``D`` dofs, ``start_in_distribution [*B, 1]`` (the paper only
    generalises to starts inside the demonstrated distribution; a warning is issued once per ProMP, the
    first time a start falls outside: a run's training and evaluation envs share one).

    The basis, the unconditioned std and the orientation are precomputed at the ``nominal_steps + 1``
    phases the env can see. The grasp composition :math:`X_{TI} X_{IE}` (the maths of
    ``promp.interest_to_end_effector``) splits into the ProMP position plus a phase-only offset
    :math:`R(q_{mean}(z)) p_{IE}` and the phase-only orientation :math:`q_{mean}(z) \circ q_{IE}`, so
    everything a step writes is affine in the weights, :math:`M(z) \mu_w^* + o(z)`, with one matrix and one
    offset per phase: a step costs one gather at each env's own phase and one matrix-vector product.

    Args:
        promp: a fitted, unbatched ``torchrl_residual.promp.ProMP`` over the 3-D position.
        orientation: the fitted ``OrientationMean`` (or any callable ``z -> [*z.shape, 4]``).
        grasp: end-effector pose in the interest frame, :math:`X_{IE}` ``[7]``; ``None`` is the identity
            (the nominal is then the interest object's pose itself).
        interest_key: key of the observed interest-object pose ``[*B, 7]`` (its position is used).
        step_count_key: key of the ``[*B, 1]`` step counter.
        nominal_steps: :math:`T_{nom}`, policy steps over which the phase runs from 0 to 1.
        cond_std: :math:`\sigma_c` (m), standard deviation of the conditioning at the start.
        confidence: level of the start's confidence region, in (0, 1).

    Raises:
        ValueError: on a batched ProMP, inconsistent ProMP/orientation shapes, a non-unit grasp quaternion,
            out-of-range parameters, or (at spec time) a missing or mis-shaped ``interest_key``.

    Examples:
        >>> from torchrl.envs import StepCounter, TransformedEnv
        >>> from torchrl_residual.testing import PoseLagEnv, synthetic_promp
        >>> promp, orientation = synthetic_promp()
        >>> nominal = ProMPNominal(promp, orientation, nominal_steps=10)
        >>> env = TransformedEnv(PoseLagEnv(batch_size=(2,)), nominal)
        >>> td = env.reset()
        >>> td["nominal_pose"].shape, td["phase"].squeeze(-1).tolist()
        (torch.Size([2, 7]), [0.0, 0.0])
        >>> bool((td["nominal_pose"][:, :3] - td["interest_pose"][:, :3]).abs().max() < 3e-3)  # at the start
        True
    """

    def __init__(
        self,
        promp,
        orientation,
        grasp: torch.Tensor | None = None,
        interest_key: str = "interest_pose",
        step_count_key: str = "step_count",
        nominal_steps: int = 80,
        cond_std: float = 1e-3,
        confidence: float = 0.99,
        nominal_key: str = "nominal_pose",
        std_key: str = "nominal_std",
        phase_key: str = "phase",
        weights_key: str = "nominal_weights",
        mahalanobis_key: str = "start_mahalanobis",
        in_distribution_key: str = "start_in_distribution",
    ):
        if not (isinstance(nominal_steps, int) and nominal_steps > 0):
            raise ValueError(f"nominal_steps: expected a positive int, got {nominal_steps!r}")
        if not cond_std > 0:
            raise ValueError(f"cond_std: expected > 0, got {cond_std!r}")
        if not 0.0 < confidence < 1.0:
            raise ValueError(f"confidence: expected a number in (0, 1), got {confidence!r}")
        out_keys = [nominal_key, std_key, phase_key, weights_key, mahalanobis_key, in_distribution_key]
        super().__init__(in_keys=[interest_key, step_count_key], out_keys=out_keys)
        self.promp, self.orientation = promp, orientation
        self.interest_key, self.step_count_key = interest_key, step_count_key
        self.nominal_key, self.std_key, self.phase_key = nominal_key, std_key, phase_key
        self.weights_key, self.mahalanobis_key, self.in_distribution_key = (
            weights_key,
            mahalanobis_key,
            in_distribution_key,
        )
        self.state_keys = (weights_key, mahalanobis_key, in_distribution_key)
        self.nominal_steps, self.cond_std, self.confidence = nominal_steps, float(cond_std), float(confidence)

        weight_mean = promp.weight_mean
        if weight_mean.ndim != 1:
            raise ValueError(
                f"ProMPNominal: promp must be unbatched, weight_mean has shape {tuple(weight_mean.shape)}"
            )
        z = torch.arange(nominal_steps + 1, dtype=weight_mean.dtype) / nominal_steps  # [K+1]
        with torch.no_grad():
            basis = promp.basis(z)  # [K+1, N]
            num_basis = basis.shape[-1]
            if weight_mean.shape[-1] % num_basis:
                raise ValueError(
                    f"ProMPNominal: weight_mean of size {weight_mean.shape[-1]} "
                    f"is not D * N with N = {num_basis} bases"
                )
            self.dofs = weight_mean.shape[-1] // num_basis
            self.num_basis = num_basis
            if self.dofs < 3:
                raise ValueError(
                    f"ProMPNominal: the ProMP must be over the 3-D position (D >= 3), got D = {self.dofs}"
                )
            std = promp.std(z).reshape(nominal_steps + 1, self.dofs)  # [K+1, D]
            orient = orientation.orientation if hasattr(orientation, "orientation") else orientation
            quat = torch.as_tensor(orient(z)).reshape(nominal_steps + 1, 4)  # [K+1, 4]
            check_unit_quat(quat, "ProMPNominal: orientation(z)")
            z0 = z[:1]
            mean0 = promp.mean(z0).reshape(self.dofs).double()  # [D]
            cov0 = promp.cov(z0).reshape(-1, self.dofs, self.dofs)[0].double()  # [D, D]
            cov0 = cov0 + 1e-12 * torch.eye(
                self.dofs, dtype=torch.float64
            ) * cov0.diagonal().mean().clamp_min(1e-12)
            precision0 = torch.linalg.inv(cov0)  # [D, D]
        self.register_buffer("quat_table", quat.to(torch.float32))
        self.register_buffer("start_mean", mean0.to(torch.float32))
        self.register_buffer("start_precision", precision0.to(torch.float32))
        self.chi2_threshold = chi2_quantile(confidence, self.dofs)
        grasp = torch.tensor([0.0, 0, 0, 1, 0, 0, 0]) if grasp is None else torch.as_tensor(grasp)
        if grasp.shape != (7,):
            raise ValueError(f"grasp: expected a pose of shape [7], got shape {tuple(grasp.shape)}")
        check_unit_quat(grasp[3:], "ProMPNominal: grasp")
        self.register_buffer("grasp", grasp.to(torch.float32))
        # X_TE = X_TI X_IE with X_TI = (p(z), q(z)): p_E = p(z) + R(q(z)) p_IE and q_E = q(z) ∘ q_IE depend on
        # the phase only through q(z), so the grasp offset and the end-effector orientation are tabulated too.
        grasp_table = pose_compose(
            torch.cat([torch.zeros(nominal_steps + 1, 3), self.quat_table], -1),
            self.grasp.expand(nominal_steps + 1, 7),
        )  # [K+1, 7]
        # Everything a step writes is affine in the weights: [nominal_pose 7 | nominal_std D | phase 1] =
        # o(z) + [S^T (mu_w * tile(phi_z)), 0], with the per-phase offset o(z) = [grasp offset 3, ee quat 4,
        # std D, z] and S [D*N, 7] summing the first three weight blocks into the position. One table row
        # per phase, [tile(phi_z) D*N | o(z) 8 + D], so a step gathers one row and does one product.
        k1, n, d = nominal_steps + 1, num_basis, self.dofs
        phase = torch.arange(k1, dtype=torch.float32) / nominal_steps  # [K+1]
        offset = torch.cat([grasp_table, std.to(torch.float32), phase.unsqueeze(-1)], -1)  # [K+1, 8 + D]
        step_table = torch.cat([basis.to(torch.float32).repeat(1, d), offset], -1)  # [K+1, D*N + 8 + D]
        position_sum = torch.zeros(d * n, 7)  # [D*N, 7]
        for i in range(3):  # position i sums the weights of ProMP dimension i times the basis
            position_sum[i * n : (i + 1) * n, i] = 1.0
        self.register_buffer("step_table", step_table)
        self.register_buffer("position_sum", position_sum)

    @property
    def basis_table(self) -> torch.Tensor:
        """Basis functions at the ``nominal_steps + 1`` phases ``[K+1, N]``."""
        return self.step_table[:, : self.num_basis]

    @property
    def grasp_offset_table(self) -> torch.Tensor:
        """Grasp offset :math:`R(q_{mean}(z)) p_{IE}` ``[K+1, 3]``."""
        dn = self.dofs * self.num_basis
        return self.step_table[:, dn : dn + 3]

    @property
    def ee_quat_table(self) -> torch.Tensor:
        r"""End-effector orientation :math:`q_{mean}(z) \circ q_{IE}` ``[K+1, 4]``."""
        dn = self.dofs * self.num_basis
        return self.step_table[:, dn + 3 : dn + 7]

    @property
    def std_table(self) -> torch.Tensor:
        """Standard deviation of the unconditioned ProMP ``[K+1, D]``."""
        dn = self.dofs * self.num_basis
        return self.step_table[:, dn + 7 : dn + 7 + self.dofs]

    # -- specs ---------------------------------------------------------------------------------------------
    def _new_specs(self, shape, device):
        f32 = torch.float32
        return {
            self.nominal_key: Unbounded((*shape, 7), dtype=f32, device=device),
            self.std_key: Unbounded((*shape, self.dofs), dtype=f32, device=device),
            self.phase_key: Bounded(0.0, 1.0, shape=(*shape, 1), dtype=f32, device=device),
            self.weights_key: Unbounded((*shape, self.dofs * self.num_basis), dtype=f32, device=device),
            self.mahalanobis_key: Unbounded((*shape, 1), dtype=f32, device=device),
            self.in_distribution_key: Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=device),
        }

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        check_spec_key(observation_spec, self.interest_key, "ProMPNominal", 7)
        check_spec_key(observation_spec, self.step_count_key, "ProMPNominal", 1)
        return super().transform_observation_spec(observation_spec)

    # -- maths ---------------------------------------------------------------------------------------------
    def condition(self, start_position: torch.Tensor) -> torch.Tensor:
        """Conditioned weight means ``[M, D*N]`` for start positions ``[M, D]`` (Sec. III-B at z = 0)."""
        dtype = self.promp.weight_mean.dtype
        cov_y = (self.cond_std**2) * torch.eye(self.dofs, dtype=dtype)
        with torch.no_grad():
            conditioned = self.promp.condition(0.0, start_position.to(dtype), cov_y)
        return conditioned.weight_mean.reshape(start_position.shape[0], -1).to(torch.float32)

    def nominal(self, weights: torch.Tensor, step_count: torch.Tensor) -> dict[str, torch.Tensor]:
        """Phase, nominal pose and unconditioned std for weights ``[*B, D*N]`` and steps ``[*B, 1]``."""
        pose, std, phase = self._evaluate(weights, step_count)
        return {self.nominal_key: pose, self.std_key: std, self.phase_key: phase}

    def _evaluate(self, weights: torch.Tensor, step_count: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(nominal_pose [*B, 7], nominal_std [*B, D], phase [*B, 1])`` from the phase table."""
        d, dn = self.dofs, self.dofs * self.num_basis
        if weights.ndim == 1 and step_count.device.type == "cpu":  # unbatched env: the phase index, a number
            offset, matrix, std, phase = self._rows()[min(max(int(step_count), 0), self.nominal_steps)]
            return torch.addmv(offset, matrix, weights), std.clone(), phase.clone()  # [7], [D], [1]
        idx = step_count.clamp(0, self.nominal_steps)  # [*B, 1]
        if idx.dtype != torch.int64:
            idx = idx.long()
        row = self.step_table[idx[..., 0]]  # [*B, D*N + 8 + D]
        # X_TE = X_TI X_IE with X_TI = (Phi_z^T mu_w, q_mean(z)): position + tabulated grasp offset, quat
        pose = row[..., dn : dn + 7] + (weights * row[..., :dn]) @ self.position_sum  # [*B, 7]
        return pose, row[..., dn + 7 : dn + 7 + d], row[..., dn + 7 + d :]

    def _rows(self) -> list[tuple[torch.Tensor, ...]]:
        """Per phase ``(o_pose [7], S^T diag(tile(phi_z)) [7, D*N], std [D], phase [1])`` for an unbatched
        step; built once, and again only when the buffers are replaced (``.to()``): a step indexes a list."""
        cache = self.__dict__.get("_row_cache")
        table, position_sum = self.step_table, self.position_sum
        if cache is None or cache[0] is not table or cache[1] is not position_sum:
            d, dn = self.dofs, self.dofs * self.num_basis
            matrix = position_sum.T * table[:, None, :dn]  # [K+1, 7, D*N]
            e = dn + 7  # where the std starts
            rows = [(r[dn:e], m, r[e : e + d], r[e + d :]) for m, r in zip(matrix, table)]
            cache = self._row_cache = (table, position_sum, rows)
        return cache[2]

    def __getstate__(self):
        state = super().__getstate__()
        state.pop("_row_cache", None)  # views of the buffers, rebuilt on first use
        return state

    def start_distance(self, start_position: torch.Tensor) -> torch.Tensor:
        """Mahalanobis distance ``[*B, 1]`` of start positions ``[*B, D]`` under the ProMP at z = 0."""
        r = start_position - self.start_mean  # [*B, D]
        return torch.einsum("...d,de,...e->...", r, self.start_precision, r).clamp_min(0).sqrt().unsqueeze(-1)

    # -- TorchRL hooks -------------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        start = require_key(tensordict_reset, self.interest_key, "ProMPNominal", 7)[
            ..., : self.dofs
        ]  # [*B, D]
        start = start.to(torch.float32)
        mask = reset_mask(tensordict, batch).reshape(-1)  # [prod B]
        flat = start.reshape(-1, self.dofs)  # [prod B, D]
        weights = torch.zeros(
            flat.shape[0], self.dofs * self.num_basis, dtype=torch.float32, device=start.device
        )
        if bool(mask.any()):
            weights[mask] = self.condition(flat[mask])  # only the envs being reset
        weights = weights.reshape(*batch, -1)  # [*B, D*N]
        dist = self.start_distance(start)  # [*B, 1]
        inside = dist.square() <= self.chi2_threshold  # [*B, 1]
        if self.promp not in _WARNED and bool((~inside.reshape(-1) & mask).any()):
            _WARNED.add(self.promp)
            worst = dist.reshape(-1)[mask].max().item()
            warnings.warn(
                f"ProMPNominal: a start position lies outside the demonstrations' "
                f"{self.confidence:.0%} region "
                f"(Mahalanobis {worst:.2f} > {math.sqrt(self.chi2_threshold):.2f}); the nominal extrapolates "
                "(paper, Sec. III-D). Reported once per ProMP; see the start_in_distribution key.",
                stacklevel=caller_stacklevel(),
            )
        step_count = require_key(tensordict_reset, self.step_count_key, "ProMPNominal", 1)
        tensordict_reset.update(self.nominal(weights, step_count))
        tensordict_reset.set(self.weights_key, weights)
        tensordict_reset.set(self.mahalanobis_key, dist)
        tensordict_reset.set(self.in_distribution_key, inside)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        weights = require_key(tensordict, self.weights_key, "ProMPNominal")
        next_tensordict.set(self.weights_key, weights)  # carry the per-env state from t to t+1
        for key in (self.mahalanobis_key, self.in_distribution_key):
            next_tensordict.set(key, require_key(tensordict, key, "ProMPNominal"))
        step_count = require_key(next_tensordict, self.step_count_key, "ProMPNominal", 1)
        pose, std, phase = self._evaluate(weights, step_count)
        next_tensordict.set(self.nominal_key, pose)
        next_tensordict.set(self.std_key, std)
        next_tensordict.set(self.phase_key, phase)
        return next_tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("ProMPNominal is an env transform: use it inside a TransformedEnv")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Offline use (e.g. on replay-buffer samples): recompute the nominal from the stored weights."""
        weights = require_key(tensordict, self.weights_key, "ProMPNominal")
        step_count = require_key(tensordict, self.step_count_key, "ProMPNominal", 1)
        return tensordict.update(self.nominal(weights, step_count))


class NominalPolicy(StateWriter):
    r"""Any nominal controller as a transform: runs a ``TensorDictModule`` on reset and after every step.

    The module reads observations (the env's, or those of earlier transforms) and writes ``out_key``,
    which :class:`~torchrl_residual.transforms.ResidualAction` reads as :math:`a_{nom}` (Sec. III-E: the
    nominal :math:`\pi_{nom}(s, t)` may be model-based, e.g. a PD or energy-based controller).

    Args:
        module: a ``TensorDictModuleBase`` whose ``out_keys`` contain ``out_key``.
        out_key: the key of the nominal action.
        spec: the spec of ``out_key`` without batch dims; by default inferred by running the module once on
            a zero observation (an ``Unbounded`` spec of the output's shape and dtype). The module's other
            ``out_keys`` are declared too, with inferred specs.

    Raises:
        ValueError: if ``module`` is not a ``TensorDictModuleBase`` or does not write ``out_key``.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_residual.testing import PoseLagEnv
        >>> class PD(torch.nn.Module):
        ...     def forward(self, ee_pose):
        ...         return -2.0 * ee_pose[..., :3]
        >>> nominal = NominalPolicy(TensorDictModule(PD(), ["ee_pose"], ["nominal_action"]))
        >>> env = TransformedEnv(PoseLagEnv(batch_size=(2,)), nominal)
        >>> env.observation_spec["nominal_action"].shape
        torch.Size([2, 3])
    """

    def __init__(self, module: TensorDictModuleBase, out_key: str = "nominal_action", spec=None):
        if not isinstance(module, TensorDictModuleBase):
            raise ValueError(f"module: expected a TensorDictModule, got {type(module).__name__}")
        if out_key not in module.out_keys:
            raise ValueError(
                f"out_key: expected one of the module's out_keys {module.out_keys}, got {out_key!r}"
            )
        super().__init__(in_keys=list(module.in_keys), out_keys=list(module.out_keys))
        self.module, self.out_key, self._spec = module, out_key, spec

    def _write(self, tensordict: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            return self.module(tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in self.module.in_keys:
            check_spec_key(observation_spec, key, "NominalPolicy")
        fake = self._write(observation_spec.zero())
        for key in self.module.out_keys:  # every output of the module is an observation
            out = fake.get(key)
            observation_spec[key] = Unbounded(out.shape, dtype=out.dtype, device=observation_spec.device)
        if self._spec is not None:
            shape = (*observation_spec.shape, *self._spec.shape)
            observation_spec[self.out_key] = self._spec.expand(*shape).to(observation_spec.device)
        return observation_spec
