r"""The interest object's offset from where the env observes it, estimated from the reward.

The env observes the interest object through the grasp it assumes: ``interest_pose`` is the end-effector
pose times the assumed ``X_EI``. The reward is the paper's pose reward of the object's *true* pose
(Sec. IV-A). A grasp error is a constant offset :math:`\delta` between the two,
:math:`x^{true}_t = x_t \circ \delta`, that no observation shows and every reward measures. With the reward
as a known function :math:`R` of the true pose (the env's ``interest_reward``), :math:`\delta` is the least-
squares fit

.. math::
    \hat\delta = \arg\min_\delta \frac{1}{N} \sum_t \big(r_t - R(x_t \circ \delta)\big)^2,
    \qquad \delta = (\delta_p, \exp(\delta_\nu)),

over the collected steps (:math:`r_t` the reward of the step into :math:`x_t`). The directional targets then
take the error of :math:`x_t \circ \hat\delta` to the goal instead of :math:`x_t`'s.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from torchrl_residual.geometry import axis_angle_to_quat, pose_compose

__all__ = ["offset_pose", "fit_interest_offset"]


def offset_pose(v: torch.Tensor) -> torch.Tensor:
    """The pose ``[7]`` of an offset ``v = (delta_p, delta_nu) [6]`` (metres, rotation vector)."""
    return torch.cat([v[:3], axis_angle_to_quat(v[3:])])


def fit_interest_offset(
    observed: torch.Tensor,
    reward: torch.Tensor,
    reward_model: Callable[[torch.Tensor], torch.Tensor],
    init: torch.Tensor | None = None,
    iterations: int = 100,
) -> tuple[torch.Tensor, float]:
    """The offset ``delta`` (module doc) that makes ``reward_model(observed o delta)`` fit ``reward``.

    Args:
        observed: the observed interest poses ``[N, 7]`` the rewards belong to.
        reward: the rewards ``[N]``.
        reward_model: the env's reward of true interest poses, ``[N, 7] -> [N]``.
        init: the starting offset ``[6]`` (the previous estimate), zero by default.
        iterations: L-BFGS iterations.

    Returns:
        ``(v [6], rms)``: the offset as ``(delta_p, delta_nu)`` and the root-mean-square reward residual.
        Where the fit does not lower the residual of ``init`` (or is not finite), ``init`` is returned.

    Examples:
        >>> from torchrl_residual.geometry import pose_compose
        >>> reward_model = lambda pose: -100 * pose[..., :3].abs().sum(-1)
        >>> identity = torch.tensor([[1.0, 0, 0, 0]]).expand(50, 4)
        >>> observed = torch.cat([torch.randn(50, 3) * 0.01, identity], -1)  # [50, 7]
        >>> truth = offset_pose(torch.tensor([0.001, -0.0005, 0.0, 0.0, 0.0, 0.0]))
        >>> reward = reward_model(pose_compose(observed, truth.expand(50, 7)))
        >>> v, rms = fit_interest_offset(observed.double(), reward.double(), reward_model)
        >>> [round(x * 1000, 2) + 0.0 for x in v[:3].tolist()], rms < 1e-6
        ([1.0, -0.5, 0.0], True)
    """
    if observed.ndim != 2 or observed.shape[-1] != 7 or reward.shape != observed.shape[:1]:
        raise ValueError(
            f"observed, reward: expected [N, 7] and [N], "
            f"got {tuple(observed.shape)} and {tuple(reward.shape)}"
        )
    observed, reward = observed.double(), reward.double()
    start = torch.zeros(6, dtype=torch.float64) if init is None else init.detach().double().clone()
    v = start.clone().requires_grad_(True)

    def mse(v: torch.Tensor) -> torch.Tensor:
        true = pose_compose(observed, offset_pose(v).expand_as(observed))  # [N, 7]
        return (reward_model(true) - reward).pow(2).mean()

    optimizer = torch.optim.LBFGS(
        [v], max_iter=iterations, line_search_fn="strong_wolfe", tolerance_grad=1e-12, tolerance_change=1e-16
    )

    def closure():
        optimizer.zero_grad()
        loss = mse(v)
        loss.backward()
        return loss

    optimizer.step(closure)
    with torch.no_grad():
        before, after = float(mse(start)), float(mse(v))
    if not (after == after and after < before):  # NaN or no better: keep the previous estimate
        return start, before**0.5
    return v.detach(), after**0.5
