r"""Conditioning a ProMP on an observed point, the Kalman-gain form of paper Sec. III-B.

Observing ``y`` with covariance ``Σ_y`` at phase ``z0`` updates the weight distribution to

.. math::
    K = Σ_ω Φ_{z0} (Σ_y + Φ_{z0}^T Σ_ω Φ_{z0})^{-1},\quad
    \bar μ_ω = μ_ω + K (y - Φ_{z0}^T μ_ω),\quad \bar Σ_ω = Σ_ω - K Φ_{z0}^T Σ_ω

with ``Φ_{z0} = I_D ⊗ φ_{z0}`` (dimension-major weights). ``y`` may carry batch dims; the covariance
update does not depend on ``y``, so an unbatched ``Σ_ω`` and ``Σ_y`` give one shared ``\bar Σ_ω``.
"""

from __future__ import annotations

from typing import Any

import torch

__all__ = ["check_observation", "condition_gaussian"]


def check_observation(
    y: Any, cov_y: Any, dim: int, dtype: torch.dtype, device: torch.device
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(y [*B, D], Σ_y [*B, D, D])`` as tensors of ``dtype``; a number ``s`` for ``cov_y`` is ``s I``.

    Raises:
        ValueError: ``y`` not ``[*B, D]`` or not finite; ``cov_y`` of the wrong shape, not finite, not
            symmetric or not positive definite.
    """
    y = torch.as_tensor(y)
    if y.ndim < 1 or y.shape[-1] != dim:
        raise ValueError(f"y: expected shape [*B, {dim}], got {tuple(y.shape)}")
    if not torch.isfinite(y).all():
        raise ValueError("y: contains NaN or Inf")
    y = y.to(dtype=dtype, device=device)
    cov_y = torch.as_tensor(cov_y, dtype=dtype, device=device)
    if cov_y.ndim == 0:
        cov_y = cov_y * torch.eye(dim, dtype=dtype, device=device)
    if cov_y.ndim < 2 or cov_y.shape[-2:] != (dim, dim):
        raise ValueError(
            f"cov_y: expected shape [{dim}, {dim}] or [*B, {dim}, {dim}], got {tuple(cov_y.shape)}"
        )
    if not torch.isfinite(cov_y).all():
        raise ValueError("cov_y: contains NaN or Inf")
    if (cov_y - cov_y.mT).abs().max().item() > 1e-8 * cov_y.abs().max().clamp_min(1e-300).item():
        raise ValueError("cov_y: not symmetric")
    if (torch.linalg.cholesky_ex(cov_y).info != 0).any():
        raise ValueError("cov_y: not positive definite")
    return y, cov_y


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
