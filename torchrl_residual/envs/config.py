"""Configuration of the simulated Ubongo insertion task (paper Sec. IV-A), one validated frozen dataclass.

:class:`UbongoEnvConfig` gathers everything the env needs: the scene
(:class:`~torchrl_residual.envs.scene.layout. SceneConfig`), the impedance gains and the unmodelled effects
(:mod:`torchrl_residual.envs.robot.gains`), the reward weights, the start region of the red shape
(:class:`~torchrl_residual.demos.StartRegion`), the workspace box bounding the commanded end-effector position
and the episode timing. ``UbongoEnvConfig.from_dict(d)`` builds it from a plain (Hydra) dict, nested by
section; unknown keys and invalid values raise ``ValueError`` naming the key.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from torchrl_residual.demos import StartRegion
from torchrl_residual.envs.robot.controller import BACKENDS, LOOPS
from torchrl_residual.envs.robot.gains import ImpedanceGains, UnmodelledEffects
from torchrl_residual.envs.scene.layout import SceneConfig

__all__ = [
    "WORKSPACE_LOW",
    "WORKSPACE_HIGH",
    "Workspace",
    "RewardWeights",
    "UbongoEnvConfig",
    "JACOBIAN_BACKENDS",
]

#: Lower corner of the box (metres, in the target frame T) the commanded end-effector position is clipped to.
WORKSPACE_LOW = (-0.20, -0.20, 0.0)
#: Upper corner of that box. The start region (about 15 cm above the goal) plus the grasp offset fits inside.
WORKSPACE_HIGH = (0.20, 0.20, 0.40)
JACOBIAN_BACKENDS = BACKENDS


def _finite(name: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name}: must be finite, got {value!r}")
    return v


def _triple(name: str, value: Any) -> tuple[float, float, float]:
    try:
        items = tuple(value)
    except TypeError:
        raise ValueError(f"{name}: expected 3 numbers, got {value!r}") from None
    if len(items) != 3:
        raise ValueError(f"{name}: expected 3 numbers, got {len(items)}")
    return tuple(_finite(f"{name}[{i}]", v) for i, v in enumerate(items))  # type: ignore[return-value]


@dataclass(frozen=True)
class Workspace:
    """Box in the target frame T (metres) the commanded end-effector position is clipped to."""

    low: tuple[float, float, float] = WORKSPACE_LOW
    high: tuple[float, float, float] = WORKSPACE_HIGH

    def __post_init__(self):
        low = _triple("workspace.low", self.low)
        high = _triple("workspace.high", self.high)
        for i in range(3):
            if not low[i] < high[i]:
                raise ValueError(f"workspace.low[{i}]={low[i]} must be below workspace.high[{i}]={high[i]}")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the paper's dense reward (Sec. IV-A).

    ``r = -w_p sum_i |p_goal,i - p_i| - w_q ||q_goal ⊖ q||`` with positions in metres and the orientation
    error in radians. The paper writes ``w_p = 1``, ``w_q = 50``; with metres the position term is then too
    weak to learn the insertion, so the default ``w_p = 100`` weighs
    centimetres like the paper's 50 weighs radians.
    """

    w_p: float = 100.0
    w_q: float = 50.0

    def __post_init__(self):
        for name in ("w_p", "w_q"):
            v = _finite(f"reward.{name}", getattr(self, name))
            if v < 0:
                raise ValueError(f"reward.{name}: must be non-negative, got {v}")
            object.__setattr__(self, name, v)


def _gains(value: Any) -> ImpedanceGains:
    if isinstance(value, ImpedanceGains):
        return value
    if isinstance(value, str):
        return ImpedanceGains.preset(value)
    if isinstance(value, Mapping):
        if "preset" in value:
            rest = {k: v for k, v in value.items() if k != "preset"}
            return ImpedanceGains.preset(value["preset"], **_checked("gains", ImpedanceGains, rest))
        return ImpedanceGains(**_checked("gains", ImpedanceGains, value))
    raise ValueError(
        f"gains: expected a preset name, a mapping or ImpedanceGains, got {type(value).__name__}"
    )


def _checked(section: str, cls: type, d: Mapping) -> dict:
    """Keys of ``d`` checked against the fields of dataclass ``cls``; lists become (hashable) tuples."""
    if not isinstance(d, Mapping):
        raise ValueError(f"{section}: expected a mapping, got {type(d).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"{section}: unknown key(s) {unknown}; valid keys are {sorted(names)}")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


def _section(section: str, cls: type, value: Any, base: Any = None):
    if isinstance(value, cls):
        return value
    kwargs = _checked(section, cls, value)
    return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)


_SECTIONS = {
    "scene": SceneConfig,
    "effects": UnmodelledEffects,
    "reward": RewardWeights,
    "start_region": StartRegion,
    "workspace": Workspace,
}


@dataclass(frozen=True)
class UbongoEnvConfig:
    """Everything that defines the simulated Ubongo insertion env (paper Sec. IV-A).

    Args:
        scene: board, shapes, clearance and friction (:class:`SceneConfig`).
        gains: Cartesian impedance gains, an :class:`ImpedanceGains` or a preset name (``"low"``, the paper's
            imprecise controller, or ``"high"``, a stiff one for the evidence checks).
        effects: unmodelled effects (block mass unknown to the controller, joint friction, grasp error).
        reward: reward weights ``w_p``, ``w_q``.
        start_region: where the red shape starts, in T (shared with the demonstrator).
        workspace: box in T the commanded end-effector position is clipped to.
        max_steps: policy steps per episode (the paper: 100 at 10 Hz); the episode is truncated after them.
        physics_steps_per_action: 1 ms physics steps (and 1 kHz controller ticks) per policy step.
        success_position_tol: metres; success when the red shape is this close to its inserted pose...
        success_angle_tol_deg: ...and within this many degrees (the paper: 5 mm and 5 degrees).
        unstable_qvel: rad/s; a joint speed above this (or NaN, or a MuJoCo warning) flags a blow-up.
        jacobian_backend: where the controller's TCP pose and Jacobian come from: ``"pytorch_kinematics"``
            (the default: a chain built from the MJCF by pytorch-kinematics, evaluated natively from its
            exported fixed transforms and joint axes) or ``"mujoco"`` (the site pose and ``mj_jacSite``, the
            reference).
        control_loop: ``"native"`` (the 100 ticks of a policy step in one C call, built at first use; the
            Python loop if it cannot be built) or ``"python"`` (one ``before_substep`` call per tick).
        ik_attempts: start poses tried at reset before giving up when inverse kinematics does not converge.

    Raises:
        ValueError: naming the key, for any invalid value.

    Examples:
        >>> from torchrl_residual.envs import UbongoEnvConfig
        >>> cfg = UbongoEnvConfig.from_dict({"gains": "high", "reward": {"w_p": 10.0}})
        >>> cfg.gains.translational_stiffness, cfg.reward.w_p, cfg.reward.w_q
        ((2000.0, 2000.0, 2000.0), 10.0, 50.0)
        >>> cfg.replace(scene={"friction": 0.7}).scene.friction
        0.7
        >>> UbongoEnvConfig(max_steps=0)
        Traceback (most recent call last):
        ...
        ValueError: max_steps: expected a positive integer, got 0
    """

    scene: SceneConfig = field(default_factory=SceneConfig)
    gains: ImpedanceGains = field(default_factory=lambda: ImpedanceGains.preset("low"))
    effects: UnmodelledEffects = field(default_factory=UnmodelledEffects)
    reward: RewardWeights = field(default_factory=RewardWeights)
    start_region: StartRegion = field(default_factory=StartRegion)
    workspace: Workspace = field(default_factory=Workspace)
    max_steps: int = 100
    physics_steps_per_action: int = 100
    success_position_tol: float = 0.005
    success_angle_tol_deg: float = 5.0
    unstable_qvel: float = 100.0
    jacobian_backend: str = "pytorch_kinematics"
    control_loop: str = "native"
    ik_attempts: int = 10

    def __post_init__(self):
        object.__setattr__(self, "gains", _gains(self.gains))
        for name, cls in _SECTIONS.items():
            object.__setattr__(self, name, _section(name, cls, getattr(self, name)))
        for name in ("max_steps", "physics_steps_per_action", "ik_attempts"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected a positive integer, got {v!r}")
        for name in ("success_position_tol", "success_angle_tol_deg", "unstable_qvel"):
            v = _finite(name, getattr(self, name))
            if v <= 0:
                raise ValueError(f"{name}: must be positive, got {v}")
            object.__setattr__(self, name, v)
        if self.control_loop not in LOOPS:
            raise ValueError(f"control_loop: expected one of {LOOPS}, got {self.control_loop!r}")
        if self.jacobian_backend not in JACOBIAN_BACKENDS:
            raise ValueError(
                f"jacobian_backend: expected one of {JACOBIAN_BACKENDS}, got {self.jacobian_backend!r}"
            )

    @classmethod
    def from_dict(cls, d: Mapping[str, Any] | None) -> UbongoEnvConfig:
        """Build from a plain dict, e.g. a Hydra config section.

        Sections (``scene``, ``effects``, ``reward``, ``start_region``, ``workspace``) are nested dicts whose
        keys are the fields of their dataclass; ``gains`` is a preset name, a dict of gains, or a dict with a
        ``preset`` key plus overrides. Missing keys keep their defaults.

        Raises:
            ValueError: on an unknown key (named, with the valid ones) or an invalid value.
        """
        return cls().replace(**dict(d or {}))

    def replace(self, **overrides: Any) -> UbongoEnvConfig:
        """A copy with ``overrides`` applied; a dict for a section updates only the keys it names (``gains``
        is rebuilt whole: a preset name, or a dict of gains over the defaults / over ``preset``)."""
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ValueError(f"UbongoEnvConfig: unknown key(s) {unknown}; valid keys are {sorted(names)}")
        kwargs = {}
        for key, value in overrides.items():
            if key in _SECTIONS and isinstance(value, Mapping):
                value = _section(key, _SECTIONS[key], value, base=getattr(self, key))
            kwargs[key] = value
        return dataclasses.replace(self, **kwargs)

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (``from_dict(cfg.to_dict()) == cfg``), e.g. for logging the run's config."""
        return dataclasses.asdict(self)

    @property
    def success_angle_tol(self) -> float:
        """The success angle tolerance in radians."""
        return math.radians(self.success_angle_tol_deg)
