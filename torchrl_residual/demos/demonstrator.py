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
from dataclasses import dataclass, fields
from typing import NamedTuple

import torch

from torchrl_residual.demos.demonstration import Demonstration
from torchrl_residual.demos.region import GOAL_POSE, StartRegion
from torchrl_residual.geometry import axis_angle_to_quat, check_unit_quat, quat_multiply, quat_slerp

__all__ = [
    "DemonstratorConfig",
    "DemonstratorOutput",
    "ScriptedDemonstrator",
    "minimum_jerk",
    "record_demonstrations",
]

_RANGES = (
    "approach_duration_s",
    "descent_duration_s",
    "hold_duration_s",
    "pre_insertion_height_m",
    "via_lift_m",
    "speed_skew",
    "orientation_align_fraction",
    "wobble_frequency_hz",
    "tremor_band_hz",
)
_SCALES = (
    "rate_hz",
    "via_lateral_m",
    "wobble_position_m",
    "wobble_angle_deg",
    "tremor_position_m",
    "tremor_angle_deg",
    "mocap_position_m",
    "mocap_angle_deg",
)


@dataclass(frozen=True)
class DemonstratorConfig:
    """Parameters of the demonstrator; ranges ``(low, high)`` are sampled uniformly per demonstration.

    Attributes:
        rate_hz: sampling rate of the motion capture.
        approach_duration_s: duration of the approach from the start to the pre-insertion pose.
        descent_duration_s: duration of the straight descent from the pre-insertion pose to the goal.
        hold_duration_s: time at rest on the goal before the recording stops. The three durations
            add up to 5.0-7.6 s by default, hence 501-761 samples; the
            hold (the hand keeps the shape in the pocket before the recording stops) gives the
            ProMP a flat end at the goal.
        pre_insertion_height_m: height of the pre-insertion pose above the goal. Above the 70 mm
            pocket walls of the task (the blue and green frames are two 35 mm cubes high) by
            15-30 mm by default, so the approach never moves sideways below the wall tops.
        via_lateral_m: the via-point (middle of the approach path) is offset from the straight line
            by up to this much in x and y.
        via_lift_m: and lifted by this much in z (a human arcs over the target).
        speed_skew: exponent ``gamma`` of the time law ``s = mj(tau ** gamma)``: below 1 the hand moves
            early and slows down late, above 1 the opposite.
        orientation_align_fraction: the orientation reaches the goal orientation at this fraction of
            the approach.
        wobble_position_m, wobble_angle_deg: RMS per axis of the low-frequency wobble at its peak.
        wobble_frequency_hz: frequency range of its sinusoids (two per axis).
        tremor_position_m, tremor_angle_deg: RMS per axis of the hand tremor.
        tremor_band_hz: frequency band of the tremor.
        mocap_position_m, mocap_angle_deg: standard deviation per axis of the white motion-capture
            noise on the position and on the rotation vector.
    """

    rate_hz: float = 100.0
    approach_duration_s: tuple[float, float] = (3.0, 4.4)
    descent_duration_s: tuple[float, float] = (1.4, 2.2)
    hold_duration_s: tuple[float, float] = (0.6, 1.0)
    pre_insertion_height_m: tuple[float, float] = (0.085, 0.10)
    via_lateral_m: float = 0.02
    via_lift_m: tuple[float, float] = (0.0, 0.03)
    speed_skew: tuple[float, float] = (0.8, 1.25)
    orientation_align_fraction: tuple[float, float] = (0.6, 0.95)
    wobble_position_m: float = 0.003
    wobble_angle_deg: float = 1.5
    wobble_frequency_hz: tuple[float, float] = (0.3, 1.2)
    tremor_position_m: float = 2e-4
    tremor_angle_deg: float = 0.05
    tremor_band_hz: tuple[float, float] = (8.0, 12.0)
    mocap_position_m: float = 5e-4
    mocap_angle_deg: float = 0.5

    def __post_init__(self) -> None:
        for name in _RANGES:
            value = getattr(self, name)
            try:
                low, high = (float(v) for v in value)
            except (TypeError, ValueError):
                raise ValueError(f"DemonstratorConfig.{name}: expected (low, high), got {value!r}") from None
            if not (math.isfinite(low) and math.isfinite(high) and 0 <= low <= high):
                raise ValueError(
                    f"DemonstratorConfig.{name}: expected finite 0 <= low <= high, got {value!r}"
                )
            object.__setattr__(self, name, (low, high))
        for name in _SCALES:
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not math.isfinite(value)
                or value < 0
            ):
                raise ValueError(f"DemonstratorConfig.{name}: expected a finite number >= 0, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.rate_hz <= 0:
            raise ValueError(f"DemonstratorConfig.rate_hz: must be positive, got {self.rate_hz}")
        if self.approach_duration_s[0] <= 0 or self.descent_duration_s[0] <= 0:
            raise ValueError("DemonstratorConfig: approach and descent durations must be positive")
        if self.speed_skew[0] <= 2.0 / 3.0:
            raise ValueError(
                f"DemonstratorConfig.speed_skew: must exceed 2/3 (zero start velocity and acceleration), "
                f"got {self.speed_skew}"
            )
        if self.orientation_align_fraction[0] <= 0 or self.orientation_align_fraction[1] > 1:
            raise ValueError(
                "DemonstratorConfig.orientation_align_fraction: must lie in (0, 1], "
                f"got {self.orientation_align_fraction}"
            )
        low, high = self.tremor_band_hz
        if not (0 < low < high < self.rate_hz / 2):
            raise ValueError(
                f"DemonstratorConfig.tremor_band_hz: need 0 < low < high < rate_hz / 2 = {self.rate_hz / 2}, "
                f"got {self.tremor_band_hz}"
            )

    def replace(self, **changes) -> DemonstratorConfig:
        """A copy with some fields changed (validated again)."""
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise ValueError(f"DemonstratorConfig.replace: unknown field(s) {sorted(unknown)}")
        return DemonstratorConfig(**{**{f.name: getattr(self, f.name) for f in fields(self)}, **changes})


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


def _rotate(rotvec: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """``exp(rotvec) ∘ q``, a perturbation expressed in T. ``[*B, 4]``."""
    return quat_multiply(axis_angle_to_quat(rotvec), q)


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

        # Per-demonstration parameters, one uniform draw [N, 11].
        u = torch.rand(n, 11, generator=generator, dtype=torch.float64)
        t_approach = _uniform(u[:, 0], cfg.approach_duration_s)  # [N]
        t_descent = _uniform(u[:, 1], cfg.descent_duration_s)  # [N]
        t_hold = _uniform(u[:, 2], cfg.hold_duration_s)  # [N]
        height = _uniform(u[:, 3], cfg.pre_insertion_height_m)  # [N]
        via = torch.stack(
            [
                (2 * u[:, 4] - 1) * cfg.via_lateral_m,
                (2 * u[:, 5] - 1) * cfg.via_lateral_m,
                _uniform(u[:, 6], cfg.via_lift_m),
            ],
            -1,
        )  # [N, 3]
        gamma = _uniform(u[:, 7], cfg.speed_skew)  # [N]
        align = _uniform(u[:, 8], cfg.orientation_align_fraction)  # [N]
        # u[:, 9:] reserved so that adding a parameter does not shift the later draws.

        duration = t_approach + t_descent + t_hold  # [N]
        length = torch.floor(duration * cfg.rate_hz + 1e-9).to(torch.int64) + 1  # [N]
        h = int(length.max())
        t = torch.arange(h, dtype=torch.float64) / cfg.rate_hz  # [H]
        tt = t[None, :]  # [1, H]

        # Position: quadratic Bézier through the via-point, skewed minimum jerk, then straight descent.
        p0 = starts[:, :3]  # [N, 3]
        p_pre = goal[:3] + torch.stack(
            [torch.zeros_like(height), torch.zeros_like(height), height], -1
        )  # [N, 3]
        control = 0.5 * (p0 + p_pre) + 2.0 * via  # [N, 3], the curve passes mid + via at s = 1/2
        tau_a = (tt / t_approach[:, None]).clamp(0.0, 1.0)  # [N, H]
        s = minimum_jerk(tau_a ** gamma[:, None])[..., None]  # [N, H, 1]
        bezier = (
            (1 - s) ** 2 * p0[:, None] + 2 * s * (1 - s) * control[:, None] + s**2 * p_pre[:, None]
        )  # [N, H, 3]
        s_d = minimum_jerk((tt - t_approach[:, None]) / t_descent[:, None])[..., None]  # [N, H, 1]
        position = bezier + s_d * (goal[:3] - p_pre)[:, None]  # [N, H, 3]

        # Orientation: slerp from the start to the goal orientation, aligned before the pre-insertion pose.
        s_q = minimum_jerk(tt / (align * t_approach)[:, None])[..., None]  # [N, H, 1]
        q0 = starts[:, None, 3:].expand(n, h, 4)
        orientation = quat_slerp(q0, goal[3:].expand(n, h, 4), s_q)  # [N, H, 4]

        # Low-frequency wobble: two sinusoids per axis, rising over the first 20 % of the approach
        # and decaying to zero at the pre-insertion pose.
        w = torch.rand(n, 2, 2, 6, generator=generator, dtype=torch.float64)  # [N, K, (freq, phase), 6]
        freq = _uniform(w[:, :, 0], cfg.wobble_frequency_hz)  # [N, K, 6]
        phase = 2 * math.pi * w[:, :, 1]  # [N, K, 6]
        wave = torch.sin(2 * math.pi * freq[:, None] * t[None, :, None, None] + phase[:, None]).sum(
            2
        )  # [N, H, 6]
        envelope = (minimum_jerk(tau_a / 0.2) * (1 - minimum_jerk(tau_a)))[..., None]  # [N, H, 1]
        wobble = wave * envelope  # [N, H, 6]; two unit sines of RMS 1/sqrt(2) each: RMS 1 at the peak
        position = position + cfg.wobble_position_m * wobble[..., :3]
        orientation = _rotate(math.radians(cfg.wobble_angle_deg) * wobble[..., 3:], orientation)
        path = torch.cat([position, orientation], -1)  # [N, H, 7]

        # Hand tremor: band-limited Gaussian noise, unit RMS scaled per axis.
        tremor = _band_limited(n, h, 6, cfg.rate_hz, cfg.tremor_band_hz, generator)  # [N, H, 6]
        hand = torch.cat(
            [
                position + cfg.tremor_position_m * tremor[..., :3],
                _rotate(math.radians(cfg.tremor_angle_deg) * tremor[..., 3:], orientation),
            ],
            -1,
        )  # [N, H, 7]

        # Motion capture: white Gaussian noise on the position and on the rotation vector.
        noise = torch.randn(n, h, 6, generator=generator, dtype=torch.float64)  # [N, H, 6]
        measured = torch.cat(
            [
                hand[..., :3] + cfg.mocap_position_m * noise[..., :3],
                _rotate(math.radians(cfg.mocap_angle_deg) * noise[..., 3:], hand[..., 3:]),
            ],
            -1,
        )  # [N, H, 7]
        return DemonstratorOutput(t, length, path, hand, measured, t_approach + t_descent)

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
