r"""Phase and normalised Gaussian basis functions of the ProMP (paper Sec. III-B).

A trajectory is read against a phase ``z in [0, 1]``. The basis has ``N`` Gaussians

.. math::
    b_j(z) = \exp\Big(-\frac{(z - c_j)^2}{2 \sigma^2}\Big),\qquad
    \phi_j(z) = \frac{b_j(z)}{\sum_k b_k(z)},

with centres ``c_j`` equally spaced over ``[-m Δ0, 1 + m Δ0]`` (``Δ0 = 1/(N-1)``, ``m = BASIS_MARGIN``;
slightly beyond [0, 1], like MP_PyTorch's and movement_primitives' outside bases) and the width
``σ = Δc / sqrt(BASIS_BANDWIDTH)`` from the centre spacing ``Δc``. The normalisation is computed as a
softmax of the exponents, so it never divides by zero.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from torchrl_residual.promp.checks import as_phase, check_num_basis

__all__ = ["BASIS_BANDWIDTH", "BASIS_MARGIN", "normalized_gaussian_basis"]

BASIS_MARGIN = 0.5
"""Basis centres extend this many [0, 1]-spacings ``1/(N-1)`` beyond each end of the phase range."""
BASIS_BANDWIDTH = 3.0
"""Gaussian width ``σ = Δc / sqrt(BASIS_BANDWIDTH)`` with ``Δc`` the centre spacing."""


def _centres_and_width(num_basis: int, dtype: torch.dtype, device: Any) -> tuple[torch.Tensor, float]:
    """Centres ``c [N]`` and the common width ``σ`` of the Gaussians (module docstring)."""
    step0 = 1.0 / (num_basis - 1)
    lo, hi = -BASIS_MARGIN * step0, 1.0 + BASIS_MARGIN * step0
    centres = torch.linspace(lo, hi, num_basis, dtype=dtype, device=device)  # [N]
    width = (hi - lo) / (num_basis - 1) / math.sqrt(BASIS_BANDWIDTH)
    return centres, width


def normalized_gaussian_basis(z: torch.Tensor, num_basis: int) -> torch.Tensor:
    """Normalised Gaussian basis ``φ(z)``, ``[*z.shape, N]``, rows summing to one (module docstring).

    Args:
        z: phases in [0, 1], any shape (a ``[T]`` grid, or ``[*B, 1]`` one phase per env).
        num_basis: ``N >= 2``.

    Raises:
        ValueError: ``z`` outside [0, 1] or not finite, ``num_basis`` not an integer ``>= 2``.

    Examples:
        >>> phi = normalized_gaussian_basis(torch.linspace(0, 1, 5, dtype=torch.float64), 4)
        >>> phi.shape, bool(torch.allclose(phi.sum(-1), torch.ones(5, dtype=torch.float64)))
        (torch.Size([5, 4]), True)
    """
    num_basis = check_num_basis(num_basis)
    z = as_phase(z)
    centres, width = _centres_and_width(num_basis, z.dtype, z.device)
    logits = -0.5 * ((z.unsqueeze(-1) - centres) / width) ** 2  # [*z, N]
    return torch.softmax(logits, dim=-1)  # [*z, N]
