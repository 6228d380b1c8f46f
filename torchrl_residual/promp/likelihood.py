r"""Likelihood of a whole trajectory under a ProMP, the score of the basis-count search (paper Sec. IV-A).

A trajectory ``Y [H, D]`` read at phases ``linspace(0, 1, H)`` has the density

.. math::
    p(\mathrm{vec}(Y)) = N\big(\mathrm{vec}(Y);\ Φ μ_ω,\ Φ Σ_ω Φ^T + R\big),\qquad
    R = \mathrm{diag}(σ_d^2) ⊗ I_H

(the fitted observation noise ``R`` keeps it proper). With ``Σ_ω = L L^T``, the Woodbury identity and the
matrix determinant lemma evaluate it in ``D N`` dimensions instead of ``D H``:

.. math::
    r^T (Φ Σ_ω Φ^T + R)^{-1} r = r^T R^{-1} r - |C^{-1} L^T Φ^T R^{-1} r|^2,\qquad
    \log\det(Φ Σ_ω Φ^T + R) = \log\det R + 2 \log\det C,

with ``C C^T = I + L^T Φ^T R^{-1} Φ L`` and the residual ``r = vec(Y) - Φ μ_ω``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import torch

from torchrl_residual.promp.basis import normalized_gaussian_basis
from torchrl_residual.promp.checks import check_num_basis

__all__ = ["cov_factor", "leave_one_out_scores", "trajectory_log_likelihood"]


def cov_factor(cov: torch.Tensor) -> torch.Tensor:
    """Symmetric eigen-factor ``L [*B, K, K]``, ``L L^T = Σ``, of ``Σ [*B, K, K]`` (which may be singular)."""
    evals, evecs = torch.linalg.eigh(cov)  # [*B, K], [*B, K, K]
    return evecs * evals.clamp_min(0.0).sqrt().unsqueeze(-2)


def trajectory_log_likelihood(
    traj: torch.Tensor, weight_mean: torch.Tensor, weight_cov: torch.Tensor, noise_var: torch.Tensor
) -> torch.Tensor:
    """``log p(vec(Y))`` by the module's equations, ``[*B]``.

    Args:
        traj: ``Y [*By, H, D]``, validated, in the ProMP's dtype.
        weight_mean: ``μ_ω [*Bm, DN]``, dimension-major.
        weight_cov: ``Σ_ω [*Bc, DN, DN]``.
        noise_var: ``σ_d^2 [D]``.
    """
    h, d = traj.shape[-2], traj.shape[-1]
    n = weight_mean.shape[-1] // d
    dtype, device = traj.dtype, traj.device
    z = torch.linspace(0.0, 1.0, h, dtype=dtype, device=device)  # [H]
    phi = normalized_gaussian_basis(z, n)  # [H, N]
    resid = traj - torch.einsum("tn,...dn->...td", phi, weight_mean.unflatten(-1, (d, n)))  # [*B, H, D]  r
    inv_noise = 1.0 / noise_var  # [D]
    u = torch.einsum("tn,...td->...dn", phi, resid * inv_noise).flatten(-2)  # [*B, DN]  Φ^T R^-1 r
    lfac = cov_factor(weight_cov)  # [*Bc, DN, DN]  L
    gram = phi.mT @ phi  # [N, N]
    gl = torch.einsum("d,nm,...dmk->...dnk", inv_noise, gram, lfac.unflatten(-2, (d, n)))  # [*Bc, D, N, DN]
    inner = lfac.mT @ gl.flatten(-3, -2)  # [*Bc, DN, DN]  L^T Φ^T R^-1 Φ L
    inner = 0.5 * (inner + inner.mT) + torch.eye(inner.shape[-1], dtype=dtype, device=device)
    chol = torch.linalg.cholesky(inner)  # [*Bc, DN, DN]  C
    v = torch.einsum("...ji,...j->...i", lfac, u)  # [*B, DN]  L^T u
    w = torch.linalg.solve_triangular(chol, v.unsqueeze(-1), upper=False).squeeze(-1)  # [*B, DN]  C^-1 L^T u
    quad = (resid**2 * inv_noise).sum((-2, -1)) - (w**2).sum(-1)  # [*B]
    logdet = h * noise_var.log().sum() + 2.0 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)  # [*B]
    return -0.5 * (quad + logdet + d * h * math.log(2.0 * math.pi))


def leave_one_out_scores(
    fit: Callable[[list[torch.Tensor], int], Any], trajs: list[torch.Tensor], candidates: Sequence[int]
) -> dict[int, float]:
    """``{N: mean held-out log-likelihood per demonstration, nats}`` over the basis counts ``candidates``.

    For each ``N``, each trajectory in turn is held out, ``fit(others, N)`` gives a ProMP and the held-out
    trajectory's ``log_likelihood`` is recorded.
    """
    scores: dict[int, float] = {}
    for n in candidates:
        n = check_num_basis(n)
        total = 0.0
        for i in range(len(trajs)):
            promp = fit(trajs[:i] + trajs[i + 1 :], n)
            total += promp.log_likelihood(trajs[i]).item()
        scores[n] = total / len(trajs)
    return scores
