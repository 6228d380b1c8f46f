"""Orientation of the nominal: per-phase average over demonstrations, and the object-centric grasp (III-D).

The paper encodes the position with a ProMP and represents the orientation as "the average over
trajectories". :class:`OrientationMean` resamples every demonstrated quaternion sequence to a common phase
grid (slerp between neighbouring samples), averages each phase over the demonstrations with the
sign-invariant eigenvector mean (:func:`torchrl_residual.geometry.quat_average`), and makes the result
sign-consistent along the phase, so that slerp between neighbouring grid points never takes the long way.

:func:`interest_to_end_effector` maps an interest-object pose in the target frame to the end-effector pose,
``X_TE = X_TI X_IE`` with the grasp ``X_IE``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from torchrl_residual import geometry
from torchrl_residual.promp.checks import as_phase

__all__ = ["OrientationMean", "interest_to_end_effector", "resample_quaternions"]


def _slerp_on_grid(grid: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """Slerp a sign-consistent sequence ``grid [P, 4]`` sampled at ``linspace(0, 1, P)`` at phases ``z``."""
    p = grid.shape[0]
    pos = z * (p - 1)  # [*z]
    idx = pos.floor().long().clamp(0, p - 2)  # [*z]
    frac = (pos - idx.to(pos.dtype)).unsqueeze(-1)  # [*z, 1]
    return geometry.quat_slerp(grid[idx], grid[idx + 1], frac)  # [*z, 4]


def resample_quaternions(q: torch.Tensor, num_phases: int) -> torch.Tensor:
    """Resample a quaternion sequence ``[H, 4]`` (at phases ``linspace(0, 1, H)``) to ``[num_phases, 4]``.

    Each output is the slerp (shortest arc) between the two neighbouring input samples.
    """
    z = torch.linspace(0.0, 1.0, num_phases, dtype=q.dtype, device=q.device)
    return _slerp_on_grid(q, z)


def _sign_consistent(q: torch.Tensor) -> torch.Tensor:
    """Flip signs along ``dim -2``: neighbours get a non-negative dot product, the first w >= 0."""
    dots = (q[..., 1:, :] * q[..., :-1, :]).sum(-1)  # [*, P-1]
    flips = torch.where(dots < 0, -1.0, 1.0).to(q.dtype)
    first = torch.where(q[..., :1, 0] < 0, -1.0, 1.0).to(q.dtype)  # [*, 1]
    signs = torch.cat([first, first * torch.cumprod(flips, dim=-1)], dim=-1)  # [*, P]
    return q * signs.unsqueeze(-1)


class OrientationMean:
    """Per-phase average orientation of the demonstrations (paper Sec. III-D), a ``[P, 4]`` grid.

    Args:
        quaternions: the averaged, sign-consistent grid ``[P, 4]`` at phases ``linspace(0, 1, P)``.

    Examples:
        >>> q = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]], dtype=torch.float64)
        >>> mean = OrientationMean.fit([q, -q], num_phases=5)
        >>> mean.orientation(torch.tensor([0.0, 1.0], dtype=torch.float64)).abs()
        tensor([[1., 0., 0., 0.],
                [0., 0., 0., 1.]], dtype=torch.float64)
    """

    def __init__(self, quaternions: torch.Tensor) -> None:
        quaternions = torch.as_tensor(quaternions)
        if quaternions.ndim != 2 or quaternions.shape[0] < 2:
            raise ValueError(
                f"quaternions: expected shape [P, 4] with P >= 2, got {tuple(quaternions.shape)}"
            )
        if not quaternions.is_floating_point():
            quaternions = quaternions.to(torch.float64)
        geometry.check_unit_quat(quaternions, "quaternions")
        self._grid = _sign_consistent(geometry.quat_normalize(quaternions))  # [P, 4]

    @property
    def quaternions(self) -> torch.Tensor:
        """The grid ``[P, 4]``, sign-consistent (neighbours have a non-negative dot product)."""
        return self._grid

    @property
    def num_phases(self) -> int:
        return self._grid.shape[0]

    @property
    def phases(self) -> torch.Tensor:
        """Phases of the grid, ``linspace(0, 1, P)``."""
        return torch.linspace(0.0, 1.0, self.num_phases, dtype=self._grid.dtype, device=self._grid.device)

    def __repr__(self) -> str:
        return f"OrientationMean(num_phases={self.num_phases}, dtype={self._grid.dtype})"

    @classmethod
    def fit(
        cls, quaternions: Sequence[torch.Tensor] | torch.Tensor, num_phases: int = 100
    ) -> OrientationMean:
        """Average demonstrated orientations ``[H_i, 4]`` (w, x, y, z; lengths may differ) per phase.

        Raises:
            ValueError: no sequence, a sequence not ``[H, 4]`` with ``H >= 2``, non-unit or non-finite
                quaternions, ``num_phases < 2``.

        Examples:
            >>> from torchrl_residual.demos import DEFAULT_DEMOS, load_demonstrations
            >>> demos = load_demonstrations(DEFAULT_DEMOS)
            >>> mean = OrientationMean.fit([d.quaternion for d in demos], num_phases=100)
            >>> mean
            OrientationMean(num_phases=100, dtype=torch.float64)
            >>> mean.orientation(torch.rand(8, 1, dtype=torch.float64)).shape  # one phase per env
            torch.Size([8, 1, 4])
        """
        if isinstance(num_phases, bool) or not isinstance(num_phases, int) or num_phases < 2:
            raise ValueError(f"num_phases: expected an integer >= 2, got {num_phases!r}")
        if isinstance(quaternions, torch.Tensor):
            if quaternions.ndim != 3:
                raise ValueError(
                    f"quaternions: a tensor must be [num_demos, H, 4], got shape {tuple(quaternions.shape)}"
                )
            quaternions = list(quaternions.unbind(0))
        if not isinstance(quaternions, Sequence) or len(quaternions) < 1:
            raise ValueError("quaternions: expected a non-empty list of [H_i, 4] tensors")
        seqs = []
        for i, q in enumerate(quaternions):
            q = torch.as_tensor(q)
            if q.ndim != 2 or q.shape[0] < 2 or q.shape[1] != 4:
                raise ValueError(f"quaternions[{i}]: expected shape [H, 4] with H >= 2, got {tuple(q.shape)}")
            if not q.is_floating_point():
                q = q.to(torch.float64)
            geometry.check_unit_quat(q, f"quaternions[{i}]")
            seqs.append(q)
        dtype = seqs[0].dtype
        for q in seqs[1:]:
            dtype = torch.promote_types(dtype, q.dtype)
        # fit time only: one resampling per demonstration (lengths differ)
        resampled = torch.stack(
            [resample_quaternions(geometry.quat_normalize(q.to(dtype)), num_phases) for q in seqs]
        )
        mean = geometry.quat_average(resampled, dim=0)  # [P, 4]
        return cls(mean)

    def orientation(self, z: torch.Tensor | float) -> torch.Tensor:
        """Average orientation at phases ``z`` (any shape, in [0, 1]): slerp on grid, ``[*z.shape, 4]``."""
        z = as_phase(z, dtype=self._grid.dtype, device=self._grid.device).to(self._grid.dtype)
        return _slerp_on_grid(self._grid, z)

    def state_dict(self) -> dict[str, Any]:
        return {"quaternions": self._grid.clone()}

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> OrientationMean:
        if "quaternions" not in state:
            raise ValueError("state: missing key 'quaternions'")
        return cls(state["quaternions"])


def interest_to_end_effector(interest_pose: torch.Tensor, grasp: torch.Tensor) -> torch.Tensor:
    """End-effector pose in the target frame from the interest-object pose, ``X_TE = X_TI X_IE`` (Sec. III-D).

    Args:
        interest_pose: ``X_TI``, ``[*B, 7]`` ``[x, y, z, qw, qx, qy, qz]``.
        grasp: ``X_IE``, the end-effector (TCP) pose in the interest frame, ``[7]`` or ``[*B, 7]``.

    Returns:
        ``[*B, 7]``.

    Raises:
        ValueError: a pose not ``[..., 7]``, not finite, with a non-unit quaternion, or shapes that do not
            broadcast.

    Examples:
        >>> interest = torch.tensor([[0.0, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)  # [B=1, 7]
        >>> grasp = torch.tensor([0.0, 0.0, 0.02, 1.0, 0.0, 0.0, 0.0], dtype=torch.float64)  # X_IE
        >>> interest_to_end_effector(interest, grasp)
        tensor([[0.0000, 0.0000, 0.1200, 1.0000, 0.0000, 0.0000, 0.0000]], dtype=torch.float64)
    """
    interest_pose, grasp = torch.as_tensor(interest_pose), torch.as_tensor(grasp)
    for name, pose in (("interest_pose", interest_pose), ("grasp", grasp)):
        if pose.ndim < 1 or pose.shape[-1] != 7:
            raise ValueError(f"{name}: expected a pose of shape [..., 7], got {tuple(pose.shape)}")
        if not torch.isfinite(pose).all():
            raise ValueError(f"{name}: contains NaN or Inf")
        geometry.check_unit_quat(pose[..., 3:], name)
    try:
        torch.broadcast_shapes(interest_pose.shape, grasp.shape)
    except RuntimeError as err:
        raise ValueError(
            f"grasp: shape {tuple(grasp.shape)} does not broadcast with interest_pose "
            f"{tuple(interest_pose.shape)}"
        ) from err
    grasp = grasp.to(dtype=interest_pose.dtype, device=interest_pose.device)
    return geometry.pose_compose(interest_pose, grasp)
