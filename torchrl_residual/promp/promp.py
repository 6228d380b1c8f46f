r"""Probabilistic Movement Primitive over a Euclidean trajectory (paper Sec. III-B), batched in torch.

A point of the trajectory at phase ``z in [0, 1]`` is ``y_z = Φ_z^T ω`` with ``Φ_z = I_D ⊗ φ_z``
(:mod:`torchrl_residual.promp.basis`) and the weights ``ω ~ N(μ_ω, Σ_ω)``. Weights are stored
**dimension-major**: ``ω = [ω_0 (N), ω_1 (N), ...]``, so ``ω.view(*B, D, N)[..., d, :]`` are the weights
of dimension ``d``. The distribution is learned by :meth:`ProMP.fit` (:mod:`torchrl_residual.promp.fitting`)
and conditioned by :meth:`ProMP.condition` (:mod:`torchrl_residual.promp.conditioning`), which returns a new
ProMP; a batch of observations gives a batch of ProMPs in one call.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from torchrl_residual.promp.basis import normalized_gaussian_basis
from torchrl_residual.promp.checks import (
    as_phase,
    check_fit_arguments,
    check_num_basis,
    check_observation,
    check_trajectories,
    check_weights,
)
from torchrl_residual.promp.conditioning import condition_gaussian
from torchrl_residual.promp.fitting import fit_gaussian, ridge_weights
from torchrl_residual.promp.likelihood import cov_factor, leave_one_out_scores, trajectory_log_likelihood

__all__ = ["ProMP"]


class ProMP:
    r"""Gaussian distribution over basis-function weights of a ``D``-dimensional trajectory, with batch dims.

    ``p(ω) = N(ω; μ_ω, Σ_ω)`` and ``p(y_z) = N(Φ_z^T μ_ω, Φ_z^T Σ_ω Φ_z)`` (paper Sec. III-B).
    Immutable: :meth:`condition` returns a new object.

    Args:
        weight_mean: ``μ_ω``, ``[*B, D*N]`` dimension-major.
        weight_cov: ``Σ_ω``, ``[*B, D*N, D*N]`` (batch dims broadcastable against ``weight_mean``'s; a
            conditioned batch with one shared covariance stores it once).
        num_basis: ``N``.
        noise_var: observation noise variance per dimension ``[D]`` (needed by :meth:`log_likelihood`).

    Raises:
        ValueError: on shapes that do not fit together, NaN/Inf, an asymmetric covariance, ``num_basis < 2``.

    Examples:
        >>> z = torch.linspace(0, 1, 50, dtype=torch.float64)
        >>> demos = [torch.stack([z + 0.1 * k, z**2, 1 - z], -1) for k in range(5)]
        >>> promp = ProMP.fit(demos, num_basis=8)
        >>> promp.mean(z).shape, promp.std(z).shape
        (torch.Size([50, 3]), torch.Size([50, 3]))
        >>> batch = promp.condition(0.0, torch.zeros(64, 3, dtype=torch.float64), 1e-6 * torch.eye(3))
        >>> batch.batch_shape, batch.mean(z).shape
        (torch.Size([64]), torch.Size([64, 50, 3]))
    """

    def __init__(
        self,
        weight_mean: torch.Tensor,
        weight_cov: torch.Tensor,
        num_basis: int,
        noise_var: torch.Tensor | None = None,
    ) -> None:
        num_basis = check_num_basis(num_basis)
        weight_mean, weight_cov, noise_var, batch_shape = check_weights(
            weight_mean, weight_cov, num_basis, noise_var
        )
        self._mean = weight_mean  # [*Bm, DN]
        self._cov = weight_cov  # [*Bc, DN, DN]
        self._num_basis = num_basis
        self._noise_var = noise_var  # [D] or None
        self._batch_shape = batch_shape

    # ------------------------------------------------------------------ properties
    @property
    def num_basis(self) -> int:
        """``N``, basis functions per dimension."""
        return self._num_basis

    @property
    def dim(self) -> int:
        """``D``, the trajectory dimension."""
        return self._mean.shape[-1] // self._num_basis

    @property
    def batch_shape(self) -> torch.Size:
        """Leading batch dims ``*B`` (empty for a ProMP fitted to demonstrations)."""
        return self._batch_shape

    @property
    def dtype(self) -> torch.dtype:
        return self._mean.dtype

    @property
    def device(self) -> torch.device:
        return self._mean.device

    @property
    def weight_mean(self) -> torch.Tensor:
        """``μ_ω``, ``[*B, D*N]`` dimension-major."""
        return self._mean.expand(*self._batch_shape, self._mean.shape[-1])

    @property
    def weight_cov(self) -> torch.Tensor:
        """``Σ_ω``, ``[*B, D*N, D*N]`` (an expanded view when the batch shares one covariance)."""
        return self._cov.expand(*self._batch_shape, *self._cov.shape[-2:])

    @property
    def noise_var(self) -> torch.Tensor | None:
        """Observation noise variance per dimension ``[D]`` (ridge residual of :meth:`fit`), or ``None``."""
        return self._noise_var

    def __repr__(self) -> str:
        shape = tuple(self.batch_shape)
        return f"ProMP(dim={self.dim}, num_basis={self.num_basis}, batch_shape={shape}, dtype={self.dtype})"

    # ------------------------------------------------------------------ trajectory distribution
    def basis(self, z: torch.Tensor | float) -> torch.Tensor:
        """Basis values ``φ(z)``, ``[*z.shape, N]``: ``[T] -> [T, N]``, ``[*B, 1] -> [*B, 1, N]``."""
        return normalized_gaussian_basis(as_phase(z, dtype=self.dtype, device=self.device), self._num_basis)

    def _phase_basis(self, z: Any) -> tuple[torch.Tensor, torch.Size]:
        """``φ [*Bz, T, N]`` for phases ``[T]`` or ``[*Bz, T]`` and the output batch shape."""
        z = as_phase(z, dtype=self.dtype, device=self.device)
        if z.ndim == 0:
            z = z.reshape(1)
        z = z.to(self.dtype)
        phi = normalized_gaussian_basis(z, self._num_basis)  # [*Bz, T, N]
        try:
            out_batch = torch.broadcast_shapes(self._batch_shape, z.shape[:-1])
        except RuntimeError as err:
            raise ValueError(
                f"z: leading dims {tuple(z.shape[:-1])} do not broadcast with batch_shape "
                f"{tuple(self._batch_shape)}"
            ) from err
        return phi, out_batch

    def _blocks(self, x: torch.Tensor) -> torch.Tensor:
        """``[*, D*N] -> [*, D, N]``."""
        return x.unflatten(-1, (self.dim, self._num_basis))

    def mean(self, z: torch.Tensor | float) -> torch.Tensor:
        """Mean trajectory ``Φ_z^T μ_ω``, ``[*B, T, D]``.

        ``z`` is ``[T]`` (one grid for the whole batch) or ``[*B, T]`` (e.g. ``[*B, 1]``: each env at its own
        phase); leading dims broadcast against :attr:`batch_shape`. A scalar is treated as ``[1]``.
        """
        phi, out_batch = self._phase_basis(z)
        mean = torch.einsum("...tn,...dn->...td", phi, self._blocks(self._mean))  # [*B, T, D]
        return mean.expand(*out_batch, *mean.shape[-2:])

    def cov(self, z: torch.Tensor | float) -> torch.Tensor:
        """Per-phase marginal covariance ``Φ_z^T Σ_ω Φ_z``, ``[*B, T, D, D]`` (phases as in :meth:`mean`)."""
        phi, out_batch = self._phase_basis(z)
        d, n = self.dim, self._num_basis
        cov4 = self._cov.unflatten(-1, (d, n)).unflatten(-3, (d, n))  # [*Bc, D, N, D, N]
        cov = torch.einsum("...tn,...dnem,...tm->...tde", phi, cov4, phi)  # [*B, T, D, D]
        return cov.expand(*out_batch, *cov.shape[-3:])

    def var(self, z: torch.Tensor | float) -> torch.Tensor:
        """Per-phase marginal variance, the diagonal of :meth:`cov`, ``[*B, T, D]``, clamped at 0.

        ``σ_d^2(z) = φ_z^T Σ_{dd} φ_z`` with ``Σ_{dd}`` dimension ``d``'s ``[N, N]`` block of ``Σ_ω``.
        """
        phi, out_batch = self._phase_basis(z)
        d, n = self.dim, self._num_basis
        blocks = (
            self._cov.unflatten(-1, (d, n)).unflatten(-3, (d, n)).diagonal(dim1=-4, dim2=-2)
        )  # [*Bc, N, N, D]  Σ_dd for every d
        var = torch.einsum("...tn,...nmd,...tm->...td", phi, blocks, phi).clamp_min(0.0)  # [*B, T, D]
        return var.expand(*out_batch, *var.shape[-2:])

    def std(self, z: torch.Tensor | float) -> torch.Tensor:
        """Per-phase marginal standard deviation ``σ_i(z)`` of paper Eq. (3), ``[*B, T, D]``."""
        return self.var(z).sqrt()

    def sample_weights(self, num_samples: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw weights ``ω ~ N(μ_ω, Σ_ω)``, ``[num_samples, *B, D*N]``."""
        if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
            raise ValueError(f"num_samples: expected a positive integer, got {num_samples!r}")
        dn = self._mean.shape[-1]
        eps = torch.randn(
            num_samples, *self._batch_shape, dn, dtype=self.dtype, device=self.device, generator=generator
        )  # [S, *B, DN]
        return self._mean + torch.einsum("...ij,...j->...i", cov_factor(self._cov), eps)

    def sample_trajectories(
        self,
        z: torch.Tensor,
        num_samples: int,
        generator: torch.Generator | None = None,
        noise: bool = False,
    ) -> torch.Tensor:
        """Draw trajectories ``Φ_z^T ω`` at phases ``z [T]``, ``[num_samples, *B, T, D]``.

        With ``noise=True`` the observation noise ``N(0, σ_d^2)`` is added to every sample.
        """
        z = as_phase(z, dtype=self.dtype, device=self.device).reshape(-1)
        phi = normalized_gaussian_basis(z.to(self.dtype), self._num_basis)  # [T, N]
        w = self._blocks(self.sample_weights(num_samples, generator))  # [S, *B, D, N]
        traj = torch.einsum("tn,...dn->...td", phi, w)  # [S, *B, T, D]
        if noise:
            if self._noise_var is None:
                raise ValueError("noise: this ProMP has no noise_var")
            eps = torch.randn(traj.shape, dtype=self.dtype, device=self.device, generator=generator)
            traj = traj + eps * self._noise_var.sqrt()
        return traj

    def log_likelihood(self, traj: torch.Tensor) -> torch.Tensor:
        r"""Log density of a whole trajectory ``[H, D]`` (or ``[*B, H, D]``) under the model, ``[*B]``.

        The trajectory is read at phases ``linspace(0, 1, H)``; its density is
        ``N(vec(Y); Φ μ_ω, Φ Σ_ω Φ^T + diag(σ_d^2) ⊗ I_H)`` (the fitted observation noise keeps it proper),
        evaluated with the Woodbury identity in ``D N`` dimensions instead of ``D H``
        (:mod:`torchrl_residual.promp.likelihood`).

        Raises:
            ValueError: no ``noise_var``, ``traj`` not ``[*B, H, D]`` with ``H >= 2``, or not finite.
        """
        if self._noise_var is None:
            raise ValueError(
                "log_likelihood: this ProMP has no noise_var (construct it with noise_var or fit it)"
            )
        traj = torch.as_tensor(traj)
        if traj.ndim < 2 or traj.shape[-1] != self.dim or traj.shape[-2] < 2:
            raise ValueError(f"traj: expected shape [H, {self.dim}] with H >= 2, got {tuple(traj.shape)}")
        if not torch.isfinite(traj).all():
            raise ValueError("traj: contains NaN or Inf")
        traj = traj.to(dtype=self.dtype, device=self.device)  # [*B, H, D]
        return trajectory_log_likelihood(traj, self._mean, self._cov, self._noise_var)

    # ------------------------------------------------------------------ conditioning
    def condition(self, z0: float | torch.Tensor, y: torch.Tensor, cov_y: torch.Tensor | float) -> ProMP:
        r"""Condition on observing ``y`` with covariance ``cov_y`` at phase ``z0`` (paper Sec. III-B).

        .. math::
            K = Σ_ω Φ_{z0} (Σ_y + Φ_{z0}^T Σ_ω Φ_{z0})^{-1},\quad
            \bar μ_ω = μ_ω + K (y - Φ_{z0}^T μ_ω),\quad \bar Σ_ω = Σ_ω - K Φ_{z0}^T Σ_ω

        with ``Φ_{z0} = I_D ⊗ φ_{z0}`` (:mod:`torchrl_residual.promp.conditioning`). The nominal trajectory
        of the paper (Sec. III-D) is ``condition(0.0, start, small_cov).mean(z)``.

        Args:
            z0: conditioning phase, a number in [0, 1].
            y: observed point ``[*B, D]``; ``*B`` broadcasts with :attr:`batch_shape`.
            cov_y: ``Σ_y``, ``[D, D]``, ``[*B, D, D]`` (symmetric positive definite) or a positive number
                (``cov_y * I``).

        Returns:
            A new ProMP with batch shape ``broadcast(batch_shape, *B)``; when ``cov_y`` and this ProMP are
            unbatched the conditioned covariance is computed once and shared by the batch.

        Raises:
            ValueError: ``z0`` not a number in [0, 1], ``y`` not ``[*B, D]`` or not finite, ``cov_y`` of the
                wrong shape, not symmetric or not positive definite.

        Examples:
            >>> z = torch.linspace(0, 1, 50, dtype=torch.float64)
            >>> demos = [torch.stack([z + 0.1 * k, (1 - z) * (1 + 0.1 * k)], -1) for k in range(4)]  # [H, 2]
            >>> promp = ProMP.fit(demos, num_basis=6)
            >>> starts = torch.tensor([[0.05, 1.05], [0.25, 1.25]], dtype=torch.float64)  # [B=2, D]
            >>> conditioned = promp.condition(0.0, starts, 1e-8)  # Σ_y = 1e-8 I
            >>> conditioned.batch_shape, conditioned.mean(0.0)[:, 0].round(decimals=4)  # passes through y
            (torch.Size([2]), tensor([[0.0500, 1.0500],
                    [0.2500, 1.2500]], dtype=torch.float64))
        """
        z0 = as_phase(z0, "z0", dtype=self.dtype, device=self.device)
        if z0.numel() != 1:
            raise ValueError(f"z0: expected a single phase, got shape {tuple(z0.shape)}")
        y, cov_y = check_observation(y, cov_y, self.dim, self.dtype, self.device)
        try:
            batch = torch.broadcast_shapes(self._batch_shape, y.shape[:-1], cov_y.shape[:-2])
        except RuntimeError as err:
            raise ValueError(
                f"y: batch dims {tuple(y.shape[:-1])} (cov_y: {tuple(cov_y.shape[:-2])}) do not broadcast "
                f"with batch_shape {tuple(self._batch_shape)}"
            ) from err
        phi0 = normalized_gaussian_basis(z0.reshape(()), self._num_basis)  # [N]
        mean, cov = condition_gaussian(self._mean, self._cov, phi0, y, cov_y)  # [*B, DN], [*Bs, DN, DN]
        out = ProMP.__new__(ProMP)  # already validated: skip the constructor's checks
        out._mean, out._cov, out._num_basis, out._noise_var = mean, cov, self._num_basis, self._noise_var
        out._batch_shape = torch.Size(batch)
        return out

    # ------------------------------------------------------------------ learning
    @staticmethod
    def fit_weights(traj: torch.Tensor, num_basis: int, ridge: float = 1e-6) -> torch.Tensor:
        """Ridge-regression weights of one trajectory ``[H, D]`` at phases ``linspace(0, 1, H)``, ``[D*N]``.

        ``ω = (Φ^T Φ + ridge · H · I)^{-1} Φ^T Y`` (dimension-major, :mod:`torchrl_residual.promp.fitting`).
        """
        (traj,) = check_trajectories([traj], min_count=1)
        return ridge_weights(traj, check_num_basis(num_basis), ridge)[0].mT.reshape(-1)

    @classmethod
    def fit(
        cls,
        trajectories: Sequence[torch.Tensor] | torch.Tensor,
        num_basis: int = 10,
        *,
        ridge: float = 1e-6,
        shrinkage: float = 0.5,
        shrinkage_target: str = "diagonal",
    ) -> ProMP:
        """Learn the weight distribution from demonstrations (:mod:`torchrl_residual.promp.fitting`).

        Per demonstration ridge regression ``ω_i = (Φ^T Φ + λ H_i I)^{-1} Φ^T Y_i``, then a Gaussian over all
        ``D N`` weights whose sample covariance is shrunk towards its diagonal; the observation noise is the
        ridge residual variance.

        Args:
            trajectories: list of ``[H_i, D]`` tensors (lengths may differ) or a ``[num_demos, H, D]`` tensor;
                each is read at phases ``linspace(0, 1, H_i)``. Needs at least 2, each with ``H_i > N``.
            num_basis: ``N >= 2`` basis functions per dimension (the paper uses 10, chosen by
                :meth:`select_num_basis`).
            ridge: ridge factor ``λ`` of the per-demonstration regression (scaled by ``H_i``).
            shrinkage: ``κ >= 0``, covariance shrinkage in pseudo-demonstrations, ``ρ = κ / (n + κ)``.
            shrinkage_target: ``"diagonal"`` (correlations towards 0, variances kept) or ``"identity"``
                (towards ``tr(S)/DN · I``, Ledoit-Wolf's target).

        Raises:
            ValueError: fewer than 2 trajectories, wrong shapes, NaN/Inf, a trajectory not longer than
                ``num_basis``, a negative ``ridge``/``shrinkage`` or an unknown ``shrinkage_target``.

        Examples:
            >>> from torchrl_residual.demos import DEFAULT_DEMOS, load_demonstrations
            >>> demos = load_demonstrations(DEFAULT_DEMOS)
            >>> promp = ProMP.fit([d.position for d in demos], num_basis=10)
            >>> promp
            ProMP(dim=3, num_basis=10, batch_shape=(), dtype=torch.float64)
            >>> promp.weight_cov.shape, promp.noise_var.shape
            (torch.Size([30, 30]), torch.Size([3]))
        """
        num_basis = check_num_basis(num_basis)
        trajs = check_trajectories(trajectories)
        check_fit_arguments(trajs, num_basis, ridge, shrinkage, shrinkage_target)
        mean, cov, noise_var = fit_gaussian(trajs, num_basis, ridge, shrinkage, shrinkage_target)
        return cls(mean, cov, num_basis, noise_var)

    @classmethod
    def select_num_basis(
        cls,
        trajectories: Sequence[torch.Tensor] | torch.Tensor,
        candidates: Sequence[int],
        **fit_kwargs: Any,
    ) -> tuple[int, dict[int, float]]:
        """Grid search over basis counts by leave-one-out log-likelihood (paper Sec. IV-A).

        For each candidate ``N``, each demonstration in turn is held out, a ProMP is fitted on the others and
        the held-out trajectory's :meth:`log_likelihood` is recorded.

        Returns:
            ``(best N, {N: mean held-out log-likelihood per demonstration, nats})``.

        Raises:
            ValueError: fewer than 3 trajectories, empty candidates or a candidate < 2.
        """
        trajs = check_trajectories(trajectories, min_count=3)
        if isinstance(candidates, (int, str)) or len(candidates) == 0:
            raise ValueError(f"candidates: expected a non-empty list of basis counts, got {candidates!r}")
        scores = leave_one_out_scores(lambda others, n: cls.fit(others, n, **fit_kwargs), trajs, candidates)
        best = max(scores, key=scores.__getitem__)
        return best, scores

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, Any]:
        """Tensors and sizes that :meth:`from_state_dict` rebuilds the ProMP from."""
        return {
            "weight_mean": self._mean.clone(),
            "weight_cov": self._cov.clone(),
            "num_basis": self._num_basis,
            "noise_var": None if self._noise_var is None else self._noise_var.clone(),
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> ProMP:
        """Rebuild a ProMP from :meth:`state_dict` (validated like the constructor)."""
        missing = {"weight_mean", "weight_cov", "num_basis"} - set(state)
        if missing:
            raise ValueError(f"state: missing keys {sorted(missing)}")
        return cls(state["weight_mean"], state["weight_cov"], int(state["num_basis"]), state.get("noise_var"))
