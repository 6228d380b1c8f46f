"""One demonstration: the pose of the interest object I in the target frame T over time, validated.

The paper records trajectories ``tau_i = [y_0, ..., y_{H_i - 1}]`` of the pose ``y = (p, q)`` of the
interest object in the target object's frame by motion capture (Sec. III-B, Sec. IV), with
per-demonstration lengths ``H_i``. :class:`Demonstration` holds one of them and checks it on construction;
the files that hold a data set are read and written by :mod:`torchrl_residual.demos.dataset`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["MIN_SAMPLES", "QUAT_NORM_TOL", "Demonstration", "build_demonstration"]

MIN_SAMPLES = 10
"""Fewest samples a demonstration may have."""
QUAT_NORM_TOL = 1e-2
"""Quaternions whose norm is off 1 by more than this are an error; smaller deviations are renormalised."""


def _as_float64(value: object, what: str) -> torch.Tensor:
    """A float64 CPU tensor from a tensor, array or nested list of real numbers."""
    if isinstance(value, torch.Tensor):
        if value.dtype == torch.bool or value.is_complex():
            raise ValueError(f"{what} is not real-valued (dtype {value.dtype})")
        return value.detach().to(device="cpu", dtype=torch.float64)
    try:
        arr = np.asarray(value)
    except ValueError:
        raise ValueError(f"{what} is not a rectangular array of numbers") from None
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"{what} is not real-valued numbers (dtype {arr.dtype})")
    return torch.from_numpy(np.array(arr, dtype=np.float64))


def _first(mask: torch.Tensor) -> int:
    """Index of the first ``True`` of a 1-D mask."""
    return int(mask.nonzero()[0, 0])


def _clean(
    t: object, position: object, quaternion: object
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Validate one demonstration and return ``(t [H], position [H, 3], quaternion [H, 4])`` in float64.

    Quaternions with a norm within ``QUAT_NORM_TOL`` of 1 are renormalised; sign flips between
    consecutive samples are undone (``q`` and ``-q`` are one rotation), and the first sample gets
    ``w >= 0``. Raises ``ValueError`` with the problem (the caller prefixes where it happened).
    """
    t = _as_float64(t, "time")
    position = _as_float64(position, "position")
    quaternion = _as_float64(quaternion, "quaternion")
    if t.ndim != 1:
        raise ValueError(f"time has shape {tuple(t.shape)}, expected [H]")
    if position.ndim != 2 or position.shape[1] != 3:
        raise ValueError(f"position has shape {tuple(position.shape)}, expected [H, 3]")
    if quaternion.ndim != 2 or quaternion.shape[1] != 4:
        raise ValueError(f"quaternion has shape {tuple(quaternion.shape)}, expected [H, 4]")
    h = t.shape[0]
    if not (position.shape[0] == h == quaternion.shape[0]):
        raise ValueError(
            f"lengths differ: time has {h} samples, position {position.shape[0]}, "
            f"quaternion {quaternion.shape[0]}"
        )
    if h < MIN_SAMPLES:
        raise ValueError(f"has {h} samples, at least {MIN_SAMPLES} are needed")
    for what, x in (("time", t[:, None]), ("position", position), ("quaternion", quaternion)):
        bad = ~torch.isfinite(x).all(-1)  # [H]
        if bad.any():
            k = _first(bad)
            raise ValueError(f"{what} contains NaN or Inf at sample {k}")
    dt = t[1:] - t[:-1]  # [H-1]
    if (dt <= 0).any():
        k = _first(dt <= 0) + 1
        raise ValueError(
            f"time is not increasing at sample {k} "
            f"(t[{k - 1}] = {t[k - 1].item():.6g}, t[{k}] = {t[k].item():.6g})"
        )
    norm = quaternion.norm(dim=-1)  # [H]
    off = (norm - 1.0).abs() > QUAT_NORM_TOL
    if off.any():
        k = _first(off)
        raise ValueError(
            f"quaternion is not unit at sample {k} (norm {norm[k].item():.6g}, tolerance {QUAT_NORM_TOL})"
        )
    quaternion = quaternion / norm[:, None]  # [H, 4]
    # Sign consistency: flip sample k when it points away from sample k-1 (after its own fix).
    step = torch.where((quaternion[1:] * quaternion[:-1]).sum(-1) < 0, -1.0, 1.0)  # [H-1]
    first = torch.where(quaternion[:1, 0] < 0, -1.0, 1.0)  # [1], first sample gets w >= 0
    sign = torch.cumprod(torch.cat([first, step]), 0)  # [H]
    return t.contiguous(), position.contiguous(), (quaternion * sign[:, None]).contiguous()


@dataclass(frozen=True, eq=False, repr=False)
class Demonstration:
    """One demonstration: the pose of the interest object I in the target frame T over time (Sec. III-B).

    On construction the inputs are validated and converted to float64 CPU tensors; quaternions
    within ``QUAT_NORM_TOL`` of unit norm are renormalised and made sign-consistent (no jump from
    ``q`` to ``-q`` between samples, first sample with ``w >= 0``).

    Attributes:
        name: label of the demonstration (e.g. ``"demo_0"`` or a CSV file's stem).
        t: ``[H]`` float64, seconds, strictly increasing (not shifted to start at 0).
        position: ``[H, 3]`` float64, metres, position of I in T.
        quaternion: ``[H, 4]`` float64, unit, (w, x, y, z), orientation of I in T.

    Raises:
        ValueError: bad shapes, different lengths, fewer than ``MIN_SAMPLES`` samples, NaN or Inf,
            non-increasing time, or a quaternion norm off by more than ``QUAT_NORM_TOL``.

    Examples:
        >>> h = 20
        >>> t = torch.arange(h) / 100.0  # [H] s, 100 Hz
        >>> position = torch.zeros(h, 3)  # [H, 3] m
        >>> quaternion = torch.tensor([1.001, 0.0, 0.0, 0.0]).repeat(h, 1)  # [H, 4], not quite unit
        >>> demo = Demonstration("demo_0", t, position, quaternion)
        >>> demo
        Demonstration(name='demo_0', H=20, duration=0.190 s)
        >>> demo.pose.shape, demo.quaternion[0]  # renormalised, float64
        (torch.Size([20, 7]), tensor([1., 0., 0., 0.], dtype=torch.float64))
    """

    name: str
    t: torch.Tensor
    position: torch.Tensor
    quaternion: torch.Tensor

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Demonstration.name: expected a non-empty str, got {self.name!r}")
        try:
            t, position, quaternion = _clean(self.t, self.position, self.quaternion)
        except ValueError as err:
            raise ValueError(f"demonstration {self.name!r}: {err}") from None
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "position", position)
        object.__setattr__(self, "quaternion", quaternion)

    @property
    def num_samples(self) -> int:
        """``H``, the number of samples."""
        return int(self.t.shape[0])

    @property
    def duration(self) -> float:
        """``t[-1] - t[0]`` in seconds."""
        return float(self.t[-1] - self.t[0])

    @property
    def pose(self) -> torch.Tensor:
        """``[H, 7]`` poses ``[x, y, z, qw, qx, qy, qz]`` of I in T."""
        return torch.cat([self.position, self.quaternion], -1)

    def __len__(self) -> int:
        return self.num_samples

    def __repr__(self) -> str:
        return f"Demonstration(name={self.name!r}, H={self.num_samples}, duration={self.duration:.3f} s)"


def build_demonstration(
    where: str, name: str, t: object, position: object, quaternion: object
) -> Demonstration:
    """A validated :class:`Demonstration`; errors are prefixed with ``where``."""
    try:
        t, position, quaternion = _clean(t, position, quaternion)
    except ValueError as err:
        raise ValueError(f"{where}: {err}") from None
    return Demonstration(name, t, position, quaternion)
