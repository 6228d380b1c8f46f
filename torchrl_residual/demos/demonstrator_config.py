"""Parameters of the scripted human demonstrator (:mod:`torchrl_residual.demos.demonstrator`), checked."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

__all__ = ["DemonstratorConfig"]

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
