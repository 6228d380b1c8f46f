"""Scripted human demonstrator: motion-capture-like recordings of the red shape I moved by hand into T.

Stands in for the paper's human demonstrations (Sec. IV: "a human demonstrator moving the objects",
recorded by motion capture as the pose of the interest object in the target frame, 5 trajectories
from different starts; Fig. 3 shows their spread shrinking toward the goal). Each demonstration:

1. starts at rest at a pose sampled in the :class:`~torchrl_residual.demos.StartRegion`;
2. approaches a pre-insertion pose straight above the pocket, aligned with the goal orientation,
   along a curved path through a randomised via-point (a quadratic Bézier curve traversed with a
   skewed minimum-jerk time law), while the orientation slerps from the start to the goal orientation;
3. descends straight down to the goal (minimum jerk) and holds there.

A low-frequency wobble of position and orientation rises at the start and decays to zero at the
pre-insertion pose, so the spread narrows toward the goal. On top: hand tremor (band-limited noise,
8-12 Hz by default, sub-millimetre) and motion-capture noise (white, 0.5 mm and 0.5 degree by
default), sampled at 100 Hz. Everything is batched over demonstrations in torch.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from torchrl_residual.demos.demonstration import Demonstration
from torchrl_residual.demos.demonstrator_config import DemonstratorConfig
from torchrl_residual.demos.region import GOAL_POSE, StartRegion
from torchrl_residual.geometry import axis_angle_to_quat, check_unit_quat, quat_multiply, quat_slerp

__all__ = [
    "DemonstratorConfig",
    "DemonstratorOutput",
    "ScriptedDemonstrator",
    "minimum_jerk",
    "record_demonstrations",
]


class DemonstratorOutput(NamedTuple):
    """A batch of ``N`` simulated recordings, padded to the longest; demonstration ``i`` is ``[:length[i]]``.

    Attributes:
        t: ``[Hmax]`` sample times, ``k / rate_hz``.
        length: ``[N]`` int64, samples per demonstration.
        path: ``[N, Hmax, 7]`` the intended motion (approach, descent, hold, with the wobble).
        hand: ``[N, Hmax, 7]`` the path with hand tremor: the object's true pose.
        measured: ``[N, Hmax, 7]`` the hand pose with motion-capture noise: what is recorded.
        goal_time: ``[N]`` time at which the path reaches the goal (end of the descent).
    """

    t: torch.Tensor
    length: torch.Tensor
    path: torch.Tensor
    hand: torch.Tensor
    measured: torch.Tensor
    goal_time: torch.Tensor


def minimum_jerk(tau: torch.Tensor) -> torch.Tensor:
    """Minimum-jerk time law ``10 tau^3 - 15 tau^4 + 6 tau^5`` on ``tau`` clamped to [0, 1]."""
    tau = tau.clamp(0.0, 1.0)
    return tau**3 * (10.0 + tau * (-15.0 + 6.0 * tau))


def _uniform(u: torch.Tensor, bounds: tuple[float, float]) -> torch.Tensor:
    return bounds[0] + (bounds[1] - bounds[0]) * u


def _band_limited(
    n: int, h: int, dims: int, rate: float, band: tuple[float, float], generator: torch.Generator
) -> torch.Tensor:
    """Gaussian noise ``[n, h, dims]`` band-passed to ``band`` (Hz) by FFT masking, unit RMS per series."""
    white = torch.randn(n, h, dims, generator=generator, dtype=torch.float64)  # [N, H, D]
    spectrum = torch.fft.rfft(white, dim=1)  # [N, H//2+1, D]
    freq = torch.fft.rfftfreq(h, d=1.0 / rate, dtype=torch.float64)  # [H//2+1]
    keep = ((freq >= band[0]) & (freq <= band[1])).to(torch.float64)[None, :, None]
    noise = torch.fft.irfft(spectrum * keep, n=h, dim=1)  # [N, H, D]
    return noise / noise.pow(2).mean(1, keepdim=True).sqrt().clamp_min(1e-300)


def _perturb(
    position: torch.Tensor, orientation: torch.Tensor, noise: torch.Tensor, metres: float, degrees: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(p + metres · n_p, exp(radians(degrees) · n_r) ∘ q)`` for ``noise = [n_p, n_r] [*B, 6]`` (in T)."""
    rotvec = math.radians(degrees) * noise[..., 3:]  # [*B, 3]
    return position + metres * noise[..., :3], quat_multiply(axis_angle_to_quat(rotvec), orientation)


class _Draws(NamedTuple):
    """Per-demonstration parameters, each ``[N]`` (``via`` is ``[N, 3]``), drawn by :func:`_draw`."""

    t_approach: torch.Tensor
    t_descent: torch.Tensor
    t_hold: torch.Tensor
    height: torch.Tensor
    via: torch.Tensor
    gamma: torch.Tensor
    align: torch.Tensor


def _draw(n: int, cfg: DemonstratorConfig, generator: torch.Generator) -> _Draws:
    """One uniform draw ``[N, 11]`` mapped onto the config's ranges; columns 9-10 are reserved, so that
    adding a parameter does not shift the later draws."""
    u = torch.rand(n, 11, generator=generator, dtype=torch.float64)  # [N, 11]
    lateral = (2 * u[:, 4:6] - 1) * cfg.via_lateral_m  # [N, 2]
    via = torch.cat([lateral, _uniform(u[:, 6:7], cfg.via_lift_m)], -1)  # [N, 3]
    return _Draws(
        t_approach=_uniform(u[:, 0], cfg.approach_duration_s),
        t_descent=_uniform(u[:, 1], cfg.descent_duration_s),
        t_hold=_uniform(u[:, 2], cfg.hold_duration_s),
        height=_uniform(u[:, 3], cfg.pre_insertion_height_m),
        via=via,
        gamma=_uniform(u[:, 7], cfg.speed_skew),
        align=_uniform(u[:, 8], cfg.orientation_align_fraction),
    )


def _intended_path(
    starts: torch.Tensor, goal: torch.Tensor, p: _Draws, t: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The motion without wobble: ``(position [N, H, 3], orientation [N, H, 4], tau_a [N, H])``.

    Position: a quadratic Bézier curve from the start through the via-point to the pre-insertion pose,
    traversed with the skewed minimum-jerk law ``s = mj(tau_a^gamma)``, then a straight minimum-jerk
    descent. Orientation: slerp from the start to the goal orientation, aligned at ``align · t_approach``.
    """
    n, h = starts.shape[0], t.shape[0]
    tt = t[None, :]  # [1, H]
    p0 = starts[:, :3]  # [N, 3]
    p_pre = goal[:3] + torch.stack([torch.zeros_like(p.height), torch.zeros_like(p.height), p.height], -1)
    control = 0.5 * (p0 + p_pre) + 2.0 * p.via  # [N, 3], the curve passes mid + via at s = 1/2
    tau_a = (tt / p.t_approach[:, None]).clamp(0.0, 1.0)  # [N, H]
    s = minimum_jerk(tau_a ** p.gamma[:, None])[..., None]  # [N, H, 1]
    bezier = (
        (1 - s) ** 2 * p0[:, None] + 2 * s * (1 - s) * control[:, None] + s**2 * p_pre[:, None]
    )  # [N, H, 3]
    s_d = minimum_jerk((tt - p.t_approach[:, None]) / p.t_descent[:, None])[..., None]  # [N, H, 1]
    position = bezier + s_d * (goal[:3] - p_pre)[:, None]  # [N, H, 3]
    s_q = minimum_jerk(tt / (p.align * p.t_approach)[:, None])[..., None]  # [N, H, 1]
    q0 = starts[:, None, 3:].expand(n, h, 4)  # [N, H, 4]
    orientation = quat_slerp(q0, goal[3:].expand(n, h, 4), s_q)  # [N, H, 4]
    return position, orientation, tau_a


def _wobble(
    t: torch.Tensor, tau_a: torch.Tensor, band: tuple[float, float], generator: torch.Generator
) -> torch.Tensor:
    """Low-frequency wobble ``[N, H, 6]``: two sines per axis with frequencies in ``band`` (Hz), rising
    over the first 20 % of the approach and decaying to zero at the pre-insertion pose; RMS 1 at the peak
    (two unit sines of RMS ``1/sqrt(2)`` each)."""
    n = tau_a.shape[0]
    w = torch.rand(n, 2, 2, 6, generator=generator, dtype=torch.float64)  # [N, K, (freq, phase), 6]
    freq = _uniform(w[:, :, 0], band)  # [N, K, 6]
    phase = 2 * math.pi * w[:, :, 1]  # [N, K, 6]
    wave = torch.sin(2 * math.pi * freq[:, None] * t[None, :, None, None] + phase[:, None]).sum(
        2
    )  # [N, H, 6]
    envelope = (minimum_jerk(tau_a / 0.2) * (1 - minimum_jerk(tau_a)))[..., None]  # [N, H, 1]
    return wave * envelope


class ScriptedDemonstrator:
    """Scripted human demonstrator (see the module docstring), batched over demonstrations.

    Args:
        config: the demonstrator's parameters.
        region: where :meth:`record` samples the starts.

    Examples:
        >>> demos = ScriptedDemonstrator().record(3, torch.Generator().manual_seed(0))
        >>> [d.name for d in demos]
        ['demo_0', 'demo_1', 'demo_2']
    """

    def __init__(self, config: DemonstratorConfig | None = None, region: StartRegion | None = None) -> None:
        self.config = DemonstratorConfig() if config is None else config
        self.region = StartRegion() if region is None else region
        if not isinstance(self.config, DemonstratorConfig):
            raise ValueError(f"config: expected a DemonstratorConfig, got {type(self.config).__name__}")
        if not isinstance(self.region, StartRegion):
            raise ValueError(f"region: expected a StartRegion, got {type(self.region).__name__}")

    def simulate(self, starts: torch.Tensor, generator: torch.Generator) -> DemonstratorOutput:
        """Simulate one recording from each start pose.

        Args:
            starts: ``[N, 7]`` start poses of I in T (N >= 1); the path starts there exactly, at rest.
            generator: a CPU generator; the result is a deterministic function of its state.

        Raises:
            ValueError: ``starts`` not a finite ``[N, 7]`` tensor with unit quaternions, or ``generator`` not
                a CPU ``torch.Generator``.
        """
        cfg = self.config
        if (
            not isinstance(starts, torch.Tensor)
            or starts.ndim != 2
            or starts.shape[-1] != 7
            or starts.shape[0] < 1
        ):
            shape = tuple(starts.shape) if isinstance(starts, torch.Tensor) else type(starts).__name__
            raise ValueError(f"starts: expected a tensor [N, 7] with N >= 1, got {shape}")
        if not isinstance(generator, torch.Generator) or generator.device.type != "cpu":
            raise ValueError("generator: expected a CPU torch.Generator")
        starts = starts.detach().to(torch.float64)
        if not torch.isfinite(starts).all():
            raise ValueError("starts: contain NaN or Inf")
        check_unit_quat(starts[:, 3:], "starts[:, 3:]")
        n = starts.shape[0]
        goal = GOAL_POSE.to(starts)  # [7]
        p = _draw(n, cfg, generator)
        duration = p.t_approach + p.t_descent + p.t_hold  # [N]
        length = torch.floor(duration * cfg.rate_hz + 1e-9).to(torch.int64) + 1  # [N]
        t = torch.arange(int(length.max()), dtype=torch.float64) / cfg.rate_hz  # [H]

        position, orientation, tau_a = _intended_path(starts, goal, p, t)  # [N, H, 3], [N, H, 4], [N, H]
        wobble = _wobble(t, tau_a, cfg.wobble_frequency_hz, generator)  # [N, H, 6]
        position, orientation = _perturb(
            position, orientation, wobble, cfg.wobble_position_m, cfg.wobble_angle_deg
        )
        path = torch.cat([position, orientation], -1)  # [N, H, 7]

        # Hand tremor: band-limited Gaussian noise, unit RMS scaled per axis.
        tremor = _band_limited(n, t.shape[0], 6, cfg.rate_hz, cfg.tremor_band_hz, generator)  # [N, H, 6]
        hand = torch.cat(
            _perturb(position, orientation, tremor, cfg.tremor_position_m, cfg.tremor_angle_deg), -1
        )  # [N, H, 7]

        # Motion capture: white Gaussian noise on the position and on the rotation vector.
        noise = torch.randn(n, t.shape[0], 6, generator=generator, dtype=torch.float64)  # [N, H, 6]
        measured = torch.cat(
            _perturb(hand[..., :3], hand[..., 3:], noise, cfg.mocap_position_m, cfg.mocap_angle_deg), -1
        )  # [N, H, 7]
        return DemonstratorOutput(t, length, path, hand, measured, p.t_approach + p.t_descent)

    def record(self, num_demos: int, generator: torch.Generator) -> list[Demonstration]:
        """Sample ``num_demos`` starts spread over the region (Latin hypercube) and return the recordings."""
        if isinstance(num_demos, bool) or not isinstance(num_demos, int) or num_demos < 1:
            raise ValueError(f"num_demos: expected an int >= 1, got {num_demos!r}")
        if not isinstance(generator, torch.Generator) or generator.device.type != "cpu":
            raise ValueError("generator: expected a CPU torch.Generator")
        starts = self.region.sample(num_demos, generator, stratified=True)  # [N, 7]
        out = self.simulate(starts, generator)
        return [
            Demonstration(f"demo_{i}", out.t[:k], out.measured[i, :k, :3], out.measured[i, :k, 3:])
            for i, k in enumerate(out.length.tolist())
        ]


def record_demonstrations(
    num_demos: int = 5,
    seed: int = 0,
    *,
    config: DemonstratorConfig | None = None,
    region: StartRegion | None = None,
) -> list[Demonstration]:
    """Record ``num_demos`` scripted human demonstrations, seeded (see :class:`ScriptedDemonstrator`).

    ``record_demonstrations(5, seed=0)`` with the default config and region reproduces
    :data:`~torchrl_residual.demos.DEFAULT_DEMOS`.

    Raises:
        ValueError: ``seed`` not an int, ``num_demos < 1``, or a ``config``/``region`` of the wrong type.

    Examples:
        >>> demos = record_demonstrations(2, seed=1, config=DemonstratorConfig(mocap_position_m=0.0))
        >>> [d.name for d in demos], demos[0].pose.shape[-1]
        (['demo_0', 'demo_1'], 7)
        >>> bool(torch.allclose(demos[0].position[-1], GOAL_POSE[:3], atol=2e-3))  # ends on the goal
        True
    """
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed: expected an int, got {seed!r}")
    generator = torch.Generator().manual_seed(seed)
    return ScriptedDemonstrator(config, region).record(num_demos, generator)
