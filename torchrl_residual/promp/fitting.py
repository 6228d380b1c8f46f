r"""Learning a ProMP's weight distribution from demonstrations (paper Sec. III-B).

Each demonstration ``Y_i [H_i, D]`` is read at phases ``linspace(0, 1, H_i)`` and regressed on the basis
``Φ_i [H_i, N]`` (:mod:`torchrl_residual.promp.basis`) by ridge regression,

.. math::
    ω_i = (Φ_i^T Φ_i + λ H_i I)^{-1} Φ_i^T Y_i,

with ``λ = ridge`` (1e-6 by default: it only tames directions the data leaves unconstrained). The weights
are stacked **dimension-major**, ``ω = [ω_0 (N), ω_1 (N), ...]``, and a Gaussian with the full covariance
across dimensions is fitted to them.

With ``n`` demonstrations and ``D N`` weights the sample covariance ``S`` has rank ``n - 1`` (4 for 5
demonstrations and 30 weights), so it is shrunk (Schäfer & Strimmer's target "D"): the correlations are
shrunk towards zero,

.. math::
    Σ_{ij} = (1 - ρ) S_{ij} \ (i \ne j),\qquad Σ_{ii} = S_{ii},\qquad ρ = \frac{κ}{n + κ},

with ``κ = shrinkage`` pseudo-demonstrations (0.5 by default: ``ρ ≈ 0.09`` for 5 demonstrations,
``→ 0`` for many). This keeps the per-weight variances, hence the per-phase marginal variances that the
variance gate reads (paper Eq. (3)), close to the demonstrations' own, while making ``Σ`` positive
definite. ``shrinkage_target="identity"`` is the classic Ledoit-Wolf target ``ν I`` (``ν = tr(S) / DN``);
it inflates the small variances near the goal and is kept for comparison.

The observation noise ``σ_d^2`` (one per dimension) is the ridge residual variance; it enters the
likelihood only, not the paper's marginal ``Φ_z^T Σ_ω Φ_z``.
"""

from __future__ import annotations

import torch

from torchrl_residual.promp.basis import normalized_gaussian_basis

__all__ = ["fit_gaussian", "ridge_weights"]


def ridge_weights(traj: torch.Tensor, num_basis: int, ridge: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Ridge weights ``ω_i [N, D]`` and residual ``Y_i - Φ_i ω_i [H, D]`` of one trajectory ``[H, D]``."""
    h = traj.shape[0]
    z = torch.linspace(0.0, 1.0, h, dtype=traj.dtype, device=traj.device)  # [H]
    phi = normalized_gaussian_basis(z, num_basis)  # [H, N]
    gram = phi.mT @ phi + ridge * h * torch.eye(num_basis, dtype=traj.dtype, device=traj.device)  # [N, N]
    w = torch.linalg.solve(gram, phi.mT @ traj)  # [N, D]
    return w, traj - phi @ w


def _shrunk_covariance(weights: torch.Tensor, shrinkage: float, target: str) -> torch.Tensor:
    """Shrinkage estimate ``Σ_ω [DN, DN]`` from weights ``[n, DN]`` (module docstring)."""
    num = weights.shape[0]
    centred = weights - weights.mean(0)  # [n, DN]
    sample_cov = centred.mT @ centred / (num - 1)  # [DN, DN]  S
    diag = sample_cov.diagonal()  # [DN]
    floor = 1e-6 * diag.mean().item() if diag.mean().item() > 0 else torch.finfo(diag.dtype).eps
    rho = shrinkage / (num + shrinkage)
    if target == "diagonal":
        cov = (1.0 - rho) * sample_cov
        cov.diagonal().copy_(diag.clamp_min(floor))
        return cov
    nu = max(diag.mean().item(), floor)
    return (1.0 - rho) * sample_cov + rho * nu * torch.eye(weights.shape[1], dtype=weights.dtype)


def fit_gaussian(
    trajs: list[torch.Tensor], num_basis: int, ridge: float, shrinkage: float, shrinkage_target: str
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(μ_ω [DN], Σ_ω [DN, DN], σ^2 [D])`` of validated trajectories ``[H_i, D]`` (module docstring)."""
    dim = trajs[0].shape[1]
    weights, sq_resid, dof = [], torch.zeros(dim, dtype=trajs[0].dtype), 0
    for traj in trajs:  # one small ridge solve per demonstration (lengths differ)
        w, resid = ridge_weights(traj, num_basis, ridge)  # [N, D], [H, D]
        weights.append(w.mT.reshape(-1))  # [DN] dimension-major
        sq_resid = sq_resid + (resid**2).sum(0)  # [D]
        dof += traj.shape[0] - num_basis
    weights = torch.stack(weights)  # [n, DN]
    cov = _shrunk_covariance(weights, shrinkage, shrinkage_target)  # [DN, DN]
    noise_var = sq_resid / dof  # [D]
    data_var = torch.cat(trajs).var(0)  # [D]
    noise_var = torch.maximum(noise_var, 1e-12 * data_var + torch.finfo(noise_var.dtype).tiny)
    return weights.mean(0), cov, noise_var
