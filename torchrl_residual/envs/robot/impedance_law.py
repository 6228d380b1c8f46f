"""The Cartesian impedance law of the paper (Sec. III-A) as a pure, batched function.

.. math::

    \\tau &= J(q)^\\top F + N(q)\\,\\big(k_{ns}(q_{ns} - q) - d_{ns}\\,\\dot q\\big)
        + C(q, \\dot q)\\dot q + g(q) \\\\
    F &= \\begin{bmatrix} K_p (p_{des} - p) \\\\ K_q (q_{des} \\ominus q) \\end{bmatrix} - D\\, J(q)\\dot q,
    \\qquad N = I - J^\\top (J J^\\top)^{-1} J

The paper prints ``+ D J dq``; with ``D`` positive that would pump energy in, so ``- D J dq`` as in
franka_ros, which also adds the null-space posture term. ``q_des ⊖ q = log(q_des q^{-1})`` is the world-frame
axis-angle error (:func:`torchrl_residual.geometry.quat_difference`). The commanded torque is then
rate-limited and clipped to the actuator limits.

:class:`~torchrl_residual.envs.robot.controller.CartesianImpedanceController` runs the same law every 1 ms
tick on a MuJoCo model; ``tests/test_controller.py`` and ``tests/test_native_loop.py`` check its Python and
native loops against this function tick by tick.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from torchrl_residual.envs.robot.gains import ImpedanceGains

__all__ = ["impedance_torque"]


def impedance_torque(
    J,
    pos_err,
    rot_err,
    dq,
    bias,
    gains: ImpedanceGains,
    *,
    nullspace_err=None,
    tau_prev=None,
    torque_limits=None,
    dt: float = 1e-3,
):
    """The impedance law of Sec. III-A for ``[*B]`` states, NumPy arrays or torch tensors (float64 advised).

    ``tau = J^T F + N (k_ns e_ns - d_ns dq) + bias`` with ``F = K [pos_err; rot_err] - D J dq``, then the
    torque-rate limit ``|tau - tau_prev| <= max_torque_rate dt`` and the clip ``|tau| <= torque_limits``.

    Args:
        J: geometric Jacobian ``[*B, 6, n]``, rows ``[v; ω]``, world frame.
        pos_err: ``p_des - p`` ``[*B, 3]`` (m).
        rot_err: ``q_des ⊖ q`` ``[*B, 3]``, world-frame axis-angle (rad).
        dq: joint velocities ``[*B, n]``.
        bias: the controller's model of ``C(q, dq) dq + g(q)``, ``[*B, n]``.
        gains: :class:`ImpedanceGains`.
        nullspace_err: ``q_ns - q`` ``[*B, n]``; ``None`` drops the null-space term.
        tau_prev: previous command ``[*B, n]`` for the rate limit; ``None`` skips it.
        torque_limits: ``[n]`` symmetric limits; ``None`` skips the clip.
        dt: control period in s (rate limit per tick = ``max_torque_rate * dt``).

    Returns:
        ``tau [*B, n]``, same type as ``J``.

    Examples:
        >>> import numpy as np
        >>> from torchrl_residual.envs import ImpedanceGains, impedance_torque
        >>> J = np.concatenate([np.eye(6), np.zeros((6, 1))], -1)  # [6, 7]
        >>> zero = np.zeros(7)
        >>> tau = impedance_torque(J, [0.01, 0.0, 0.0], [0.0, 0.0, 0.0], zero, zero, ImpedanceGains())
        >>> tau.round(3).tolist()  # K_p = 200 N/m on 1 cm along x
        [2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    """
    is_torch = isinstance(J, torch.Tensor)
    if is_torch:

        def arr(x):
            return torch.as_tensor(x, dtype=J.dtype, device=J.device)

        solve, cat, mn, mx = torch.linalg.solve, torch.cat, torch.minimum, torch.maximum
    else:

        def arr(x):
            return np.asarray(x, dtype=np.result_type(J, np.float64))

        solve, cat, mn, mx = np.linalg.solve, np.concatenate, np.minimum, np.maximum
    J, pos_err, rot_err, dq, bias = (arr(x) for x in (J, pos_err, rot_err, dq, bias))
    if J.shape[-2] != 6:
        raise ValueError(f"J: expected shape [*B, 6, n], got {tuple(J.shape)}")
    n = J.shape[-1]
    if pos_err.shape[-1] != 3 or rot_err.shape[-1] != 3:
        raise ValueError(
            f"pos_err, rot_err: expected [*B, 3], got {tuple(pos_err.shape)}, {tuple(rot_err.shape)}"
        )
    if dq.shape[-1] != n or bias.shape[-1] != n:
        raise ValueError(f"dq, bias: expected [*B, {n}], got {tuple(dq.shape)}, {tuple(bias.shape)}")
    K, D = arr(gains.stiffness()), arr(gains.damping())  # [6]
    Jt = J.swapaxes(-1, -2)  # [*B, n, 6]
    twist = (J @ dq[..., None])[..., 0]  # [*B, 6]
    wrench = K * cat([pos_err, rot_err], -1) - D * twist  # [*B, 6]
    tau = (Jt @ wrench[..., None])[..., 0] + bias  # [*B, n]
    if nullspace_err is not None:
        t = gains.nullspace_stiffness * arr(nullspace_err) - gains.nullspace_damping_value * dq  # [*B, n]
        JJt = J @ Jt + gains.regularization * arr(np.eye(6))  # [*B, 6, 6]
        x = solve(JJt, (J @ t[..., None]))  # [*B, 6, 1]
        tau = tau + t - (Jt @ x)[..., 0]  # N t = t - J^T (J J^T)^{-1} J t
    if tau_prev is not None and math.isfinite(gains.max_torque_rate):
        step = gains.max_torque_rate * dt
        tau_prev = arr(tau_prev)
        tau = mn(mx(tau, tau_prev - step), tau_prev + step)
    if torque_limits is not None:
        lim = arr(torque_limits)
        tau = mn(mx(tau, -lim), lim)
    return tau
