"""NumPy poses ``[x, y, z, qw, qx, qy, qz]`` with MuJoCo's C helpers, for the per-step paths of the env.

The same convention as :mod:`torchrl_residual.geometry` (``X_a X_b`` maps frame b into a's parent), one C
call per product instead of torch's per-call overhead at batch 1.
"""

from __future__ import annotations

import mujoco
import numpy as np

__all__ = ["pose_mul", "pose_inv", "quat_angle", "site_pose", "check_pose", "IDENTITY_POSE"]

#: The identity pose ``[0, 0, 0, 1, 0, 0, 0]``.
IDENTITY_POSE = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])


def pose_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``X_a X_b`` of two ``[7]`` poses, ``[7]``.

    Examples:
        >>> import numpy as np
        >>> a = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])  # 1 m along x, 180 deg about z
        >>> pose_mul(a, np.array([1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])).round(12).tolist()
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    """
    out = np.empty(7)
    mujoco.mju_rotVecQuat(out[:3], b[:3], a[3:])
    out[:3] += a[:3]
    mujoco.mju_mulQuat(out[3:], a[3:], b[3:])
    return out


def pose_inv(a: np.ndarray) -> np.ndarray:
    """``X_a^{-1}`` of a ``[7]`` pose, ``[7]``."""
    out = np.empty(7)
    mujoco.mju_negQuat(out[3:], a[3:])
    mujoco.mju_rotVecQuat(out[:3], -a[:3], out[3:])
    return out


def quat_angle(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Shortest-path angle ``|q1 ⊖ q2|`` in radians between unit quaternions ``[*B, 4] -> [*B]``.

    The NumPy twin of :func:`torchrl_residual.geometry.quat_angle` (``tests/test_task.py`` compares them).
    """
    q1, q2 = np.broadcast_arrays(np.asarray(q1, dtype=np.float64), np.asarray(q2, dtype=np.float64))
    out = np.empty(q1.shape[:-1])  # [*B]
    v = np.empty(3)
    for i in np.ndindex(out.shape):
        mujoco.mju_subQuat(v, np.ascontiguousarray(q1[i]), np.ascontiguousarray(q2[i]))
        out[i] = np.linalg.norm(v)
    return out


def site_pose(physics, site) -> np.ndarray:
    """World pose ``[7]`` of an MJCF site element in a dm_control ``Physics``."""
    bound = physics.bind(site)
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.asarray(bound.xmat, dtype=np.float64))
    return np.concatenate([np.asarray(bound.xpos, dtype=np.float64), quat])


def check_pose(pose, name: str) -> np.ndarray:
    """``pose`` as a float64 ``[7]`` copy with its quaternion normalised.

    Raises:
        ValueError: naming ``name``, for a wrong shape, NaN or Inf, or a quaternion norm off 1 by over 1e-3.
    """
    pose = np.array(pose, dtype=np.float64)
    if pose.shape != (7,):
        raise ValueError(f"{name}: expected a pose of shape [7] (x, y, z, qw, qx, qy, qz), got {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise ValueError(f"{name}: contains NaN or Inf: {pose.tolist()}")
    norm = float(np.linalg.norm(pose[3:]))
    if abs(norm - 1.0) > 1e-3:
        raise ValueError(f"{name}: quaternion norm deviates from 1 by {abs(norm - 1.0):.3g} (tolerance 1e-3)")
    pose[3:] /= norm
    return pose
