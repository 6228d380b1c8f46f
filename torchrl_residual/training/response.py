r"""The controller's response, estimated from the learner's own episodes: how much of a set-point change the
pose shows ``d`` steps later, per axis, and the lead ``d`` the directional target reads its error at.

The directional target divides the pose error by the response (``G = L / r(d)``,
:mod:`~torchrl_residual.training.directional`). Each episode records the set-point the env received
:math:`s_t` and the pose :math:`c_t` before each step, so the response is identified from them, per axis
:math:`i`, by least squares on a finite impulse response of the set-point's changes (the env starts at rest
on its set-point, :math:`s_{-1} = c_0`):

.. math::
    c_{i,t+1} - c_{i,t} = \sum_{k=0}^{K-1} h_{i,k}\, (s_{i,t-k} - s_{i,t-k-1}), \qquad
    r_i(d) = \sum_{k=0}^{d-1} h_{i,k},

so :math:`r_i(d)` is the step response ``d`` steps after a set-point step, what
``python -m torchrl_residual.diagnostics.step_response`` measures by two rollouts from one start. The rows
of the fit are the first ``K`` gated steps of each episode (``beta > 0``: where the residual reaches the env
and its corrections begin, in free motion); later steps carry the contact with the target, where the pose
cannot follow the set-point and a linear response does not hold (with every gated step the fit reads 19-30 %
less than the step response of free motion on the default task). The regressors reach back over the whole
episode. Positions are in the env's frame, rotations are
rotation vectors relative to the episode's first orientation. The lead is the first ``d`` at which the
position axes' mean response reaches half its value at the horizon ``K``: past the dead time, before
the rise settles.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_residual.geometry import quat_difference, quat_normalize

__all__ = ["HORIZON", "MIN_ROWS", "estimate_response", "pose_path", "response_lead", "response_statistics"]

#: ``K``: steps of the impulse response fitted (2 s at the paper's 10 Hz).
HORIZON = 20
#: Fewest rows a fit needs: five per coefficient (the first ``K`` gated steps of five episodes).
MIN_ROWS = 5 * HORIZON


def pose_path(pose: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """Positions and rotation vectors relative to ``reference`` (a unit quaternion ``[4]``): ``[T, 7] -> [T,
    6]``."""
    q = quat_normalize(pose[:, 3:].double())  # [T, 4]
    rotation = quat_difference(q, quat_normalize(reference.double()).expand_as(q))  # [T, 3]
    return torch.cat([pose[:, :3].double(), rotation], -1)


def _episode_rows(episode: TensorDictBase, horizon: int, keys: tuple) -> tuple[torch.Tensor, torch.Tensor]:
    """The regressors ``[N, K, 6]`` and the pose changes ``[N, 6]`` of one episode's first ``K`` gated
    steps."""
    pose_key, setpoint_key, beta_key = keys
    c_pose = torch.cat([episode[pose_key], episode["next", pose_key][-1:]])  # [T + 1, 7]
    reference = c_pose[0, 3:]
    c = pose_path(c_pose, reference)  # [T + 1, 6]
    s = pose_path(episode[setpoint_key], reference)  # [T, 6]
    ds = s - torch.cat([c[:1], s[:-1]])  # [T, 6]: s_t - s_{t-1}, s_{-1} = c_0
    padded = torch.cat([ds.new_zeros(horizon - 1, 6), ds])  # [T + K - 1, 6]
    history = padded.unfold(0, horizon, 1).flip(-1).transpose(1, 2)  # [T, K, 6]: ds_t, ds_{t-1}, ...
    beta = episode[beta_key].reshape(-1) if beta_key is not None else torch.ones(len(s))  # [T]
    gated = (beta > 1e-3).nonzero().reshape(-1)[:horizon]  # [N <= K] step indices
    return history[gated], (c[1:] - c[:-1])[gated]


def response_statistics(
    episode: TensorDictBase,
    horizon: int = HORIZON,
    pose_key: NestedKey = "ee_pose",
    setpoint_key: NestedKey = ("next", "env_action"),
    beta_key: NestedKey | None = "beta",
) -> tuple[torch.Tensor, ...]:
    """One episode's share of the least-squares fit: ``X^T X [6, K, K]``, ``X^T y [6, K]`` per axis and the
    number of its rows ``[]`` (the normal equations add over episodes).

    ``episode [T]`` holds the pose before each step ``pose_key`` and after it ``("next", pose_key)``
    (``[T, 7]``: position, unit quaternion), the set-point the env received ``setpoint_key`` ``[T, 7]`` and
    the residual's weight ``beta_key`` ``[T, 1]`` (``None``: every step counts, an env without a gate): any
    env's rollout whose action is a pose set-point."""
    x, y = _episode_rows(episode, horizon, (pose_key, setpoint_key, beta_key))  # [N, K, 6], [N, 6]
    x = x.permute(2, 0, 1)  # [6, N, K]
    return x.transpose(1, 2) @ x, (x.transpose(1, 2) @ y.T.unsqueeze(-1)).squeeze(-1), torch.tensor(len(y))


def estimate_response(
    statistics: Sequence[tuple[torch.Tensor, ...]], horizon: int = HORIZON
) -> torch.Tensor | None:
    """The step response ``[K, 6]`` (row ``d - 1``: ``r(d)``) fitted to finished episodes (module doc).

    Args:
        statistics: :func:`response_statistics` of each episode.
        horizon: ``K``, the impulse response's length (the statistics' own).

    Returns:
        ``None`` while the episodes hold fewer than ``MIN_ROWS`` gated steps or no axis is identified. An
        axis whose set-point did not vary enough to identify it (an ill-conditioned fit) takes the mean
        response of the identified axes of its kind (positions, rotations), else of all identified axes.
    """
    if not statistics or int(sum(n for _, _, n in statistics)) < max(MIN_ROWS, 5 * horizon):
        return None
    xtx = sum(a for a, _, _ in statistics)  # [6, K, K]
    xty = sum(b for _, b, _ in statistics)  # [6, K]
    identified = torch.linalg.cond(xtx) < 1e12  # [6]; NaN (an axis never moved) counts as not
    if not bool(identified.any()):
        return None
    eye = torch.eye(horizon, dtype=xtx.dtype)
    h = torch.linalg.solve(torch.where(identified[:, None, None], xtx, eye), xty)  # [6, K]
    curve = h.cumsum(-1).T  # [K, 6]
    for kind in (slice(0, 3), slice(3, 6)):
        known = identified[kind]
        pool = curve[:, kind][:, known] if bool(known.any()) else curve[:, identified]  # [K, n]
        curve[:, kind] = torch.where(known, curve[:, kind], pool.mean(-1, keepdim=True))
    return curve.float()


def response_lead(curve: torch.Tensor) -> int:
    """The lead ``d >= 1``: the first step at which the position axes' mean response reaches half its value
    at the horizon (``curve [K, 6]`` from :func:`estimate_response`)."""
    position = curve[:, :3].mean(-1)  # [K]
    reached = (position >= 0.5 * position[-1]).nonzero()
    return int(reached[0]) + 1 if reached.numel() else curve.shape[0]
