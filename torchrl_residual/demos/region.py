"""Start region of the insertion task: where the interest object I starts, as poses in the target frame T.

The paper's demonstrations start "from different initial configurations" (Sec. IV) and the
policy is evaluated from starts inside the demonstrated distribution (Sec. III-B). The
region is shared by the scripted demonstrator and the env's reset (``docs/design.md``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from torchrl_residual.geometry import axis_angle_to_quat, check_unit_quat, quat_difference, quat_multiply

__all__ = ["GOAL_POSE", "StartRegion"]

GOAL_POSE = torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
"""The inserted pose of the interest object I in the target frame T, ``[7]`` float64: the identity.

Shared module constant: do not modify it in place (``GOAL_POSE.clone()`` if you need a copy).
"""


def _triple(value: object, name: str) -> tuple[float, float, float]:
    """Three finite floats from a sequence (or a 1-D tensor), else ``ValueError`` naming ``name``."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().tolist()
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != 3:
        raise ValueError(f"StartRegion.{name}: expected 3 numbers (x, y, z), got {value!r}")
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"StartRegion.{name}: expected 3 numbers (x, y, z), got {value!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"StartRegion.{name}: values must be finite, got {out}")
    return out  # type: ignore[return-value]


@dataclass(frozen=True)
class StartRegion:
    r"""Box of start poses of I in T: a position box and a rotation box around the goal orientation.

    A pose is in the region when

    .. math::
        |p - c| \le h \ \text{(per axis)}, \qquad
        |\log(q \circ q_g^{-1})|_k \le \theta_k \ \text{(per axis-angle component } k\text{)},

    with ``c = center``, ``h = half_extent``, ``theta = radians(max_angle_deg)`` and ``q_g`` the
    goal orientation ``GOAL_POSE[3:]`` (the identity). The default region lies 15 cm above the goal,
    ±3, ±3, ±2 cm wide and ±3 degrees about each axis.

    Args:
        center: box centre ``(x, y, z)`` in T, metres.
        half_extent: non-negative half widths of the box, metres.
        max_angle_deg: non-negative bounds of the rotation-vector components, degrees, each at most 90.

    Raises:
        ValueError: a field is not three finite numbers, a half extent is negative, or an angle
            bound is outside [0, 90] degrees.

    Examples:
        >>> region = StartRegion()
        >>> poses = region.sample(4, torch.Generator().manual_seed(0))
        >>> poses.shape, bool(region.contains(poses).all())
        (torch.Size([4, 7]), True)
    """

    center: tuple[float, float, float] = (0.0, 0.0, 0.15)
    half_extent: tuple[float, float, float] = (0.03, 0.03, 0.02)
    max_angle_deg: tuple[float, float, float] = (3.0, 3.0, 3.0)

    def __post_init__(self) -> None:
        for name in ("center", "half_extent", "max_angle_deg"):
            object.__setattr__(self, name, _triple(getattr(self, name), name))
        if min(self.half_extent) < 0:
            raise ValueError(f"StartRegion.half_extent: must be non-negative, got {self.half_extent}")
        if min(self.max_angle_deg) < 0 or max(self.max_angle_deg) > 90:
            raise ValueError(
                f"StartRegion.max_angle_deg: must lie in [0, 90] degrees, got {self.max_angle_deg}"
            )

    @property
    def low(self) -> torch.Tensor:
        """Lower corner of the position box, ``[3]`` float64."""
        return torch.tensor(self.center, dtype=torch.float64) - torch.tensor(
            self.half_extent, dtype=torch.float64
        )

    @property
    def high(self) -> torch.Tensor:
        """Upper corner of the position box, ``[3]`` float64."""
        return torch.tensor(self.center, dtype=torch.float64) + torch.tensor(
            self.half_extent, dtype=torch.float64
        )

    def sample(
        self,
        n: int,
        generator: torch.Generator | None = None,
        *,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
        stratified: bool = False,
    ) -> torch.Tensor:
        """Sample ``n`` start poses ``[n, 7]`` of I in T, uniformly in the region.

        Position uniform in the box; orientation ``exp(r) ∘ q_g`` with every component of the
        axis-angle vector ``r`` uniform in ``±max_angle``. One ``[n, 6]`` uniform draw from
        ``generator`` (in float64 on the generator's device), so the result is deterministic given
        the generator state, and the first ``k`` rows of ``sample(n)`` equal ``sample(k)`` from the
        same state.

        Args:
            n: number of poses, ``>= 0``.
            generator: source of randomness; the global RNG when ``None``.
            dtype: floating dtype of the result.
            device: device of the result (default: the generator's device, else CPU).
            stratified: Latin-hypercube sampling: each of the 6 coordinates takes one value in each
                of ``n`` equal strata of its range, in a random order. A demonstrator who spreads a
                few starts over the workspace; with it, 5 demonstrations cover the region the env
                starts from, so the ProMP's ``z = 0`` distribution contains the env's starts
                (paper Sec. III-D: generalisation within the demonstrated distribution).
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f"StartRegion.sample: n must be a non-negative int, got {n!r}")
        if not dtype.is_floating_point:
            raise ValueError(f"StartRegion.sample: dtype must be a floating dtype, got {dtype}")
        gen_device = generator.device if generator is not None else torch.device("cpu")
        u = torch.rand(n, 6, generator=generator, dtype=torch.float64, device=gen_device)  # [n, 6]
        if stratified and n > 0:
            keys = torch.rand(n, 6, generator=generator, dtype=torch.float64, device=gen_device)
            strata = keys.argsort(dim=0).to(torch.float64)  # [n, 6], a random permutation per column
            u = (strata + u) / n
        center = torch.tensor(self.center, dtype=torch.float64, device=gen_device)  # [3]
        half = torch.tensor(self.half_extent, dtype=torch.float64, device=gen_device)  # [3]
        max_rad = torch.deg2rad(torch.tensor(self.max_angle_deg, dtype=torch.float64, device=gen_device))
        position = center + (2.0 * u[:, :3] - 1.0) * half  # [n, 3]
        rotvec = (2.0 * u[:, 3:] - 1.0) * max_rad  # [n, 3]
        goal_q = GOAL_POSE[3:].to(gen_device)  # [4]
        quaternion = quat_multiply(axis_angle_to_quat(rotvec), goal_q.expand(n, 4))  # [n, 4]
        pose = torch.cat([position, quaternion], -1)  # [n, 7]
        return pose.to(device=device if device is not None else gen_device, dtype=dtype)

    def contains(self, poses: torch.Tensor) -> torch.Tensor:
        """Whether each pose ``[*B, 7]`` of I in T lies in the region, ``bool [*B]``.

        The bounds get a tolerance of ``100 eps`` of the poses' dtype, so poses sampled in float64
        and cast to float32 are still inside.

        Raises:
            ValueError: ``poses`` is not a floating ``[*B, 7]`` tensor of finite values with unit
                quaternions.
        """
        if not isinstance(poses, torch.Tensor) or not poses.is_floating_point():
            raise ValueError(
                f"StartRegion.contains: poses must be a floating tensor [*B, 7], got {type(poses)}"
            )
        if poses.shape[-1:] != (7,):
            raise ValueError(f"StartRegion.contains: poses must have shape [*B, 7], got {tuple(poses.shape)}")
        if not torch.isfinite(poses).all():
            raise ValueError("StartRegion.contains: poses contain NaN or Inf")
        check_unit_quat(poses[..., 3:], "StartRegion.contains: poses[..., 3:]")
        tol = 100.0 * torch.finfo(poses.dtype).eps
        kw = {"dtype": poses.dtype, "device": poses.device}
        center = torch.tensor(self.center, **kw)  # [3]
        half = torch.tensor(self.half_extent, **kw)  # [3]
        max_rad = torch.deg2rad(torch.tensor(self.max_angle_deg, **kw))  # [3]
        in_box = ((poses[..., :3] - center).abs() <= half + tol).all(-1)  # [*B]
        rotvec = quat_difference(poses[..., 3:], GOAL_POSE[3:].to(**kw).expand_as(poses[..., 3:]))  # [*B, 3]
        in_rot = (rotvec.abs() <= max_rad + tol).all(-1)  # [*B]
        return in_box & in_rot
