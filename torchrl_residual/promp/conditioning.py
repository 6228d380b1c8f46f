r"""Conditioning a ProMP on an observed point, the Kalman-gain form of paper Sec. III-B.

Observing ``y`` with covariance ``Σ_y`` at phase ``z0`` updates the weight distribution to

.. math::
    K = Σ_ω Φ_{z0} (Σ_y + Φ_{z0}^T Σ_ω Φ_{z0})^{-1},\quad
    \bar μ_ω = μ_ω + K (y - Φ_{z0}^T μ_ω),\quad \bar Σ_ω = Σ_ω - K Φ_{z0}^T Σ_ω

with ``Φ_{z0} = I_D ⊗ φ_{z0}`` (dimension-major weights). ``y`` may carry batch dims; the covariance
update does not depend on ``y``, so an unbatched ``Σ_ω`` and ``Σ_y`` give one shared ``\bar Σ_ω``.
"""

from __future__ import annotations

import torch

__all__ = ["condition_gaussian"]


def condition_gaussian(
    weight_mean: torch.Tensor,
    weight_cov: torch.Tensor,
    phi0: torch.Tensor,
    y: torch.Tensor,
    cov_y: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""``(\bar μ_ω [*B, DN], \bar Σ_ω [*Bs, DN, DN])`` by the module's equations.

    Args:
        weight_mean: ``μ_ω [*Bm, DN]``, dimension-major.
        weight_cov: ``Σ_ω [*Bc, DN, DN]``.
        phi0: the basis at the conditioning phase, ``φ_{z0} [N]``.
        y: observation ``[*By, D]``.
        cov_y: ``Σ_y [*Bo, D, D]``, symmetric positive definite.
    """
    n = phi0.shape[-1]
    d = weight_mean.shape[-1] // n
    sigma_phi = torch.einsum("...ien,n->...ie", weight_cov.unflatten(-1, (d, n)), phi0)  # [*Bc, DN, D]
    phi_sigma_phi = torch.einsum("...dne,n->...de", sigma_phi.unflatten(-2, (d, n)), phi0)  # [*Bc, D, D]
    innov_cov = cov_y + 0.5 * (phi_sigma_phi + phi_sigma_phi.mT)  # [*Bs, D, D]  Σ_y + Φ^T Σ_ω Φ
    chol = torch.linalg.cholesky(innov_cov)  # [*Bs, D, D]
    gain_t = torch.cholesky_solve(sigma_phi.mT, chol)  # [*Bs, D, DN]  K^T
    innov = y - weight_mean.unflatten(-1, (d, n)) @ phi0  # [*B, D]  y - Φ^T μ_ω
    mean = weight_mean + torch.einsum("...de,...d->...e", gain_t, innov)  # [*B, DN]
    cov = weight_cov - sigma_phi @ gain_t  # [*Bs, DN, DN]
    return mean, 0.5 * (cov + cov.mT)
