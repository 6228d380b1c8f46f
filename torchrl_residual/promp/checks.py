"""Checks of the ProMP's inputs at the boundary: each raises ``ValueError`` naming the input and the problem.

The maths modules (:mod:`~torchrl_residual.promp.basis`, :mod:`~torchrl_residual.promp.fitting`,
:mod:`~torchrl_residual.promp.conditioning`, :mod:`~torchrl_residual.promp.likelihood`) take checked tensors.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch

__all__ = [
    "SHRINKAGE_TARGETS",
    "as_phase",
    "check_fit_arguments",
    "check_num_basis",
    "check_observation",
    "check_trajectories",
    "check_weights",
]

SHRINKAGE_TARGETS = ("diagonal", "identity")
"""Targets of the covariance shrinkage: correlations towards 0, or towards ``tr(S)/DN · I``."""


def check_num_basis(num_basis: Any) -> int:
    """``num_basis`` if it is an integer ``>= 2``, else ``ValueError`` naming it."""
    if isinstance(num_basis, bool) or not isinstance(num_basis, int) or num_basis < 2:
        raise ValueError(f"num_basis: expected an integer >= 2, got {num_basis!r}")
    return num_basis


def as_phase(z: Any, name: str = "z", dtype: torch.dtype = torch.float64, device: Any = None) -> torch.Tensor:
    """Phase tensor in [0, 1] (any shape), or ``ValueError`` naming ``name``.

    Floating tensors keep their dtype; integer tensors and other inputs become ``dtype``.
    """
    if isinstance(z, torch.Tensor):
        if not (z.is_floating_point() or z.dtype in (torch.int64, torch.int32)):
            raise ValueError(f"{name}: expected a real tensor of phases, got dtype {z.dtype}")
        z = z.to(dtype=dtype if not z.is_floating_point() else z.dtype, device=device or z.device)
    else:
        try:
            z = torch.as_tensor(z, dtype=dtype, device=device)
        except (TypeError, ValueError, RuntimeError) as err:
            raise ValueError(f"{name}: expected phases in [0, 1], got {z!r}") from err
    if z.numel():
        if not torch.isfinite(z).all():
            raise ValueError(f"{name}: phase contains NaN or Inf")
        lo, hi = z.min().item(), z.max().item()
        if lo < 0.0 or hi > 1.0:
            raise ValueError(f"{name}: phase must lie in [0, 1], got values in [{lo:.6g}, {hi:.6g}]")
    return z


def check_weights(
    weight_mean: Any, weight_cov: Any, num_basis: int, noise_var: Any
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Size]:
    """``(μ_ω [*Bm, DN], Σ_ω [*Bc, DN, DN], σ^2 [D] or None, batch shape)`` of a common float dtype.

    Raises:
        ValueError: naming ``weight_mean``, ``weight_cov`` or ``noise_var``: shapes that do not fit
            together, NaN/Inf, an asymmetric covariance, a non-positive noise variance.
    """
    weight_mean = torch.as_tensor(weight_mean)
    weight_cov = torch.as_tensor(weight_cov)
    if not weight_mean.is_floating_point():
        weight_mean = weight_mean.to(torch.float64)
    dtype = torch.promote_types(weight_mean.dtype, weight_cov.dtype)
    if not dtype.is_floating_point:
        dtype = torch.float64
    weight_mean, weight_cov = weight_mean.to(dtype), weight_cov.to(dtype=dtype, device=weight_mean.device)
    if weight_mean.ndim < 1 or weight_mean.shape[-1] % num_basis or weight_mean.shape[-1] == 0:
        raise ValueError(
            f"weight_mean: expected [*B, D*N] with N={num_basis}, got shape {tuple(weight_mean.shape)}"
        )
    dn = weight_mean.shape[-1]
    if weight_cov.ndim < 2 or weight_cov.shape[-2:] != (dn, dn):
        raise ValueError(f"weight_cov: expected [*B, {dn}, {dn}], got shape {tuple(weight_cov.shape)}")
    try:
        batch_shape = torch.broadcast_shapes(weight_mean.shape[:-1], weight_cov.shape[:-2])
    except RuntimeError as err:
        raise ValueError(
            f"weight_cov: batch shape {tuple(weight_cov.shape[:-2])} does not broadcast with "
            f"weight_mean's {tuple(weight_mean.shape[:-1])}"
        ) from err
    for name, t in (("weight_mean", weight_mean), ("weight_cov", weight_cov)):
        if not torch.isfinite(t).all():
            raise ValueError(f"{name}: contains NaN or Inf")
    asym = (weight_cov - weight_cov.mT).abs().max().item()
    scale = weight_cov.diagonal(dim1=-2, dim2=-1).abs().max().item()
    if asym > 1e-6 * max(scale, torch.finfo(dtype).tiny) + 1e-300:
        raise ValueError(f"weight_cov: not symmetric (max |Σ - Σ^T| = {asym:.3g})")
    if noise_var is not None:
        noise_var = torch.as_tensor(noise_var, dtype=dtype, device=weight_mean.device).reshape(-1)
        if noise_var.shape != (dn // num_basis,):
            raise ValueError(f"noise_var: expected shape [{dn // num_basis}], got {tuple(noise_var.shape)}")
        if not torch.isfinite(noise_var).all() or (noise_var <= 0).any():
            raise ValueError("noise_var: must be finite and positive")
    return weight_mean, weight_cov, noise_var, batch_shape


def check_trajectories(trajectories: Any, min_count: int = 2) -> list[torch.Tensor]:
    """List of ``[H_i, D]`` float tensors (common dtype, float64 for non-float input), validated.

    Raises:
        ValueError: naming ``trajectories`` or ``trajectories[i]``: not a list or ``[num_demos, H, D]``
            tensor, fewer than ``min_count``, a shape not ``[H, D]`` with ``H >= 2``, NaN/Inf, or
            dimensions that differ.
    """
    if isinstance(trajectories, torch.Tensor):
        if trajectories.ndim != 3:
            raise ValueError(
                f"trajectories: a tensor must be [num_demos, H, D], got shape {tuple(trajectories.shape)}"
            )
        trajectories = list(trajectories.unbind(0))
    if not isinstance(trajectories, Sequence) or isinstance(trajectories, str):
        raise ValueError(
            f"trajectories: expected a list of [H_i, D] tensors, got {type(trajectories).__name__}"
        )
    if len(trajectories) < min_count:
        raise ValueError(f"trajectories: need at least {min_count} trajectories, got {len(trajectories)}")
    out = []
    for i, traj in enumerate(trajectories):
        traj = torch.as_tensor(traj)
        if traj.ndim != 2 or traj.shape[0] < 2 or traj.shape[1] < 1:
            raise ValueError(f"trajectories[{i}]: expected shape [H, D] with H >= 2, got {tuple(traj.shape)}")
        if not traj.is_floating_point():
            traj = traj.to(torch.float64)
        if not torch.isfinite(traj).all():
            raise ValueError(f"trajectories[{i}]: contains NaN or Inf")
        out.append(traj)
    dim = out[0].shape[1]
    for i, traj in enumerate(out):
        if traj.shape[1] != dim:
            raise ValueError(
                f"trajectories[{i}]: dimension {traj.shape[1]} differs from trajectories[0]'s {dim}"
            )
    dtype = out[0].dtype
    for traj in out[1:]:
        dtype = torch.promote_types(dtype, traj.dtype)
    return [traj.to(dtype) for traj in out]


def check_fit_arguments(
    trajs: list[torch.Tensor], num_basis: int, ridge: Any, shrinkage: Any, shrinkage_target: Any
) -> None:
    """``ValueError`` naming the argument of :meth:`ProMP.fit` that is out of range."""
    if not (isinstance(ridge, (int, float)) and math.isfinite(ridge) and ridge >= 0):
        raise ValueError(f"ridge: expected a finite number >= 0, got {ridge!r}")
    if not (isinstance(shrinkage, (int, float)) and math.isfinite(shrinkage) and shrinkage >= 0):
        raise ValueError(f"shrinkage: expected a finite number >= 0, got {shrinkage!r}")
    if shrinkage_target not in SHRINKAGE_TARGETS:
        raise ValueError(f"shrinkage_target: expected 'diagonal' or 'identity', got {shrinkage_target!r}")
    for i, traj in enumerate(trajs):
        if traj.shape[0] <= num_basis:
            raise ValueError(
                f"trajectories[{i}]: has {traj.shape[0]} samples, needs more than num_basis={num_basis}"
            )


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
