"""Quaternions and poses, batched, (w, x, y, z) like MuJoCo.

Built on :mod:`pytorch_kinematics.transforms` (its ``rotation_conversions``, PyTorch3D's); only what it
lacks is written here (the shortest-path difference ``q1 ⊖ q2`` of the paper's impedance law, a batched
slerp that does not mutate its inputs, the eigenvector rotation average, poses).

A pose is a ``[*B, 7]`` tensor ``[x, y, z, qw, qx, qy, qz]``. Every function
accepts leading batch dimensions and works in float32 and float64.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path
from types import ModuleType

import torch


def _rotation_conversions() -> ModuleType:
    """``pytorch_kinematics.transforms.rotation_conversions``, a module that imports only torch.

    ``import pytorch_kinematics`` also imports its URDF and MJCF parsers, MuJoCo when it is installed and
    matplotlib (through ``arm_pytorch_utilities``). The transforms and the ProMP import this module, and
    they must work without the simulator and the plotting stack, so the one file is loaded on its own
    unless the package has been imported already.
    """
    name = "pytorch_kinematics.transforms.rotation_conversions"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec("pytorch_kinematics")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("torchrl_residual.geometry needs the pytorch-kinematics package")
    path = Path(next(iter(spec.submodule_search_locations)), "transforms", "rotation_conversions.py")
    if not path.is_file():  # another layout: the package as it is
        from pytorch_kinematics import transforms

        return transforms
    file_spec = importlib.util.spec_from_file_location("torchrl_residual._pk_rotation_conversions", path)
    module = importlib.util.module_from_spec(file_spec)
    file_spec.loader.exec_module(module)
    return module


pkt = _rotation_conversions()

__all__ = [
    "quat_multiply",
    "quat_conjugate",
    "quat_apply",
    "quat_canonical",
    "quat_normalize",
    "quat_exp",
    "axis_angle_to_quat",
    "quat_to_axis_angle",
    "quat_difference",
    "quat_angle",
    "quat_slerp",
    "quat_average",
    "quat_to_matrix",
    "matrix_to_quat",
    "pose_compose",
    "pose_invert",
    "pose_apply",
    "check_unit_quat",
    "hamilton_signs",
]


def hamilton_signs() -> torch.Tensor:
    """``[16, 4]`` float32 sign matrix ``H``, ``(a ∘ b)_k = sum_ij a_i b_j H[4 i + j, k]`` (w, x, y, z)."""
    signs = torch.zeros(4, 4, 4)
    for k, i, j, sign in [
        (0, 0, 0, 1), (0, 1, 1, -1), (0, 2, 2, -1), (0, 3, 3, -1),
        (1, 0, 1, 1), (1, 1, 0, 1), (1, 2, 3, 1), (1, 3, 2, -1),
        (2, 0, 2, 1), (2, 1, 3, -1), (2, 2, 0, 1), (2, 3, 1, 1),
        (3, 0, 3, 1), (3, 1, 2, 1), (3, 2, 1, -1), (3, 3, 0, 1),
    ]:  # fmt: skip
        signs[i, j, k] = sign
    return signs.reshape(16, 4)


_HAMILTON = {torch.float32: hamilton_signs(), torch.float64: hamilton_signs().double()}  # CPU copies


def quat_multiply(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``q1 ∘ q2`` (rotate by ``q2`` first, then ``q1``), broadcast. ``[*B, 4]``.

    The raw product is returned (no sign canonicalisation), so ``quat_multiply(q, identity) == q``.
    Computed as the outer product ``q1 q2^T`` times one ``[16, 4]`` sign matrix (two kernels instead of
    the 16 products and 12 sums of ``pytorch_kinematics.quaternion_raw_multiply``, same values).
    """
    if q1.ndim == 1 and q2.ndim == 1:  # two quaternions: torch.outer, one kernel
        outer = torch.outer(q1, q2).view(16)  # [16]
    else:
        outer = (q1.unsqueeze(-1) * q2.unsqueeze(-2)).flatten(-2)  # [*B, 16]
    signs = _HAMILTON.get(outer.dtype) if outer.device.type == "cpu" else None
    if signs is None:
        signs = _HAMILTON[torch.float32].to(outer)
    return outer @ signs  # [*B, 4]


def quat_conjugate(q: torch.Tensor) -> torch.Tensor:
    """Conjugate, the inverse of a unit quaternion. ``[*B, 4]``."""
    return pkt.quaternion_invert(q)


def quat_apply(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors ``v [*B, 3]`` by unit quaternions ``q [*B, 4]``."""
    point = torch.cat([torch.zeros_like(v[..., :1]), v], -1)  # pure quaternion [0, v], [*B, 4]
    return quat_multiply(quat_multiply(q, point), pkt.quaternion_invert(q))[..., 1:]  # q ∘ [0, v] ∘ q^-1


def quat_canonical(q: torch.Tensor) -> torch.Tensor:
    """Sign canonicalisation: the representative with ``w >= 0`` (``q`` and ``-q`` are one rotation)."""
    return pkt.standardize_quaternion(q)


def quat_normalize(q: torch.Tensor) -> torch.Tensor:
    """Unit-norm quaternion ``[*B, 4]``."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(q.dtype).tiny)


def quat_exp(h: torch.Tensor) -> torch.Tensor:
    """Quaternion exponential of the pure quaternion ``[0, h]``: ``[cos|h|, sin|h| h / |h|]``, ``[*B, 4]``.

    Written ``[cos|h|, sinc(|h| / π) h]`` (``torch.sinc(x) = sin(πx) / (πx)``): exactly the identity at
    ``h = 0``, finite gradients there. ``h [*B, 3]`` is half the rotation vector (see
    :func:`axis_angle_to_quat`).
    """
    angle = torch.linalg.vector_norm(h, dim=-1, keepdim=True)  # [*B, 1]
    return torch.cat([torch.cos(angle), torch.sinc(angle * (1.0 / math.pi)) * h], -1)


def axis_angle_to_quat(v: torch.Tensor) -> torch.Tensor:
    """Exponential map: axis-angle ``[*B, 3]`` to unit quaternion ``[*B, 4]``, ``quat_exp(v / 2)``.

    ``dq = [cos(|v|/2), v/|v| sin(|v|/2)]`` (paper, Sec. III-E): exactly the identity at ``v = 0``.
    """
    return quat_exp(0.5 * v)


def quat_to_axis_angle(q: torch.Tensor) -> torch.Tensor:
    """Logarithmic map, shortest path: unit quaternion ``[*B, 4]`` to axis-angle ``[*B, 3]``.

    The angle ``|r|`` lies in [0, pi].
    """
    return pkt.quaternion_to_axis_angle(quat_canonical(q))


def quat_difference(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """The paper's ``q1 ⊖ q2`` as an axis-angle vector ``[*B, 3]`` in the world frame.

    Returns ``r`` with ``exp(r) ∘ q2 = q1`` and ``|r| <= pi`` (shortest path), i.e.
    ``log(q1 ∘ q2^{-1})``. This is the orientation error of the impedance law (Sec. III-A)
    and of the reward (Sec. IV-A).
    """
    return quat_to_axis_angle(quat_multiply(q1, quat_conjugate(q2)))


def quat_angle(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """Geodesic angle in radians between two rotations, ``[*B]``, sign-invariant."""
    return quat_difference(q1, q2).norm(dim=-1)


def quat_slerp(q1: torch.Tensor, q2: torch.Tensor, t: torch.Tensor | float) -> torch.Tensor:
    """Spherical linear interpolation along the shortest arc, broadcast over ``[*B]``.

    Args:
        q1, q2: unit quaternions ``[*B, 4]``.
        t: interpolation weight, a float or a ``[*B, 1]`` (or broadcastable) tensor;
            ``t = 0`` gives ``q1`` and ``t = 1`` gives ``q2`` (up to sign).
    """
    t = torch.as_tensor(t, dtype=q1.dtype, device=q1.device)
    dot = (q1 * q2).sum(-1, keepdim=True)
    q2 = torch.where(dot < 0, -q2, q2)
    dot = dot.abs().clamp(max=1.0)
    theta = torch.acos(dot)
    sin_theta = torch.sin(theta)
    close = sin_theta < 1e-6
    safe_sin = torch.where(close, torch.ones_like(sin_theta), sin_theta)
    w1 = torch.where(close, 1.0 - t, torch.sin((1.0 - t) * theta) / safe_sin)
    w2 = torch.where(close, t, torch.sin(t * theta) / safe_sin)
    return quat_normalize(w1 * q1 + w2 * q2)


def quat_average(q: torch.Tensor, weights: torch.Tensor | None = None, dim: int = -2) -> torch.Tensor:
    """Average rotation of a set of quaternions (Markley et al. 2007, eigenvector method).

    The average is the eigenvector of ``M = sum_i w_i q_i q_i^T`` with the largest
    eigenvalue; it is invariant to the sign of every ``q_i``. Returned canonical (``w >= 0``).

    Args:
        q: ``[*B, K, 4]`` quaternions, averaged over ``dim`` (default the set dimension ``K``).
        weights: optional ``[*B, K]`` non-negative weights.
    """
    q = q.movedim(dim, -2)  # [*B, K, 4]
    if weights is None:
        weights = torch.ones(q.shape[:-1], dtype=q.dtype, device=q.device)  # [*B, K]
    else:
        weights = weights.movedim(dim + 1 if dim < 0 else dim, -1)
    m = torch.einsum("...k,...ki,...kj->...ij", weights, q, q)  # [*B, 4, 4]
    _, vecs = torch.linalg.eigh(m)
    return quat_canonical(vecs[..., -1])  # [*B, 4]


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrix ``[*B, 3, 3]`` of a unit quaternion ``[*B, 4]``."""
    return pkt.quaternion_to_matrix(q)


def matrix_to_quat(m: torch.Tensor) -> torch.Tensor:
    """Unit quaternion ``[*B, 4]`` (canonical, ``w >= 0``) of a rotation matrix ``[*B, 3, 3]``."""
    return quat_canonical(pkt.matrix_to_quaternion(m))


def pose_compose(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pose composition ``X_a X_b`` of ``[*B, 7]`` poses: ``p = p_a + R_a p_b``, ``q = q_a ∘ q_b``."""
    p = a[..., :3] + quat_apply(a[..., 3:], b[..., :3])
    q = quat_multiply(a[..., 3:], b[..., 3:])
    return torch.cat([p, q], -1)


def pose_invert(a: torch.Tensor) -> torch.Tensor:
    """Inverse pose ``X_a^{-1}``: ``p = -R_a^T p_a``, ``q = q_a^{-1}``. ``[*B, 7]``."""
    q_inv = quat_conjugate(a[..., 3:])
    return torch.cat([-quat_apply(q_inv, a[..., :3]), q_inv], -1)


def pose_apply(a: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Transform points ``[*B, 3]`` by poses ``[*B, 7]``."""
    return a[..., :3] + quat_apply(a[..., 3:], points)


def check_unit_quat(q: torch.Tensor, name: str, atol: float = 1e-3) -> None:
    """Raise ``ValueError`` naming ``name`` if ``q`` is not a finite unit quaternion ``[..., 4]``."""
    if q.shape[-1:] != (4,):
        raise ValueError(f"{name}: expected quaternions of shape [..., 4], got {tuple(q.shape)}")
    if not torch.isfinite(q).all():
        raise ValueError(f"{name}: quaternion contains NaN or Inf")
    err = (q.norm(dim=-1) - 1.0).abs().max().item() if q.numel() else 0.0
    if err > atol:
        raise ValueError(f"{name}: quaternion norm deviates from 1 by {err:.3g} (tolerance {atol})")
