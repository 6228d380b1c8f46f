"""The training configuration: one typed dataclass per group, registered in Hydra's ConfigStore.

The dataclasses hold every default, type and range check. Hydra composes ``conf/config.yaml`` on top of
:class:`TrainConfig` (registered as ``train_schema``), and
:func:`~torchrl_residual.training.validation.validate_config` turns the composed config (or a plain dict,
e.g. a run's ``summary.json``) into a checked :class:`TrainConfig`.

Ranges are declared once, as field metadata (:func:`bounded`, :func:`one_of`); checks between fields live
in a ``check`` method of their dataclass. Learners are selected by ``agent.name`` and each has its own
dataclass in :data:`AGENT_CONFIGS`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore

__all__ = [
    "TrainConfig",
    "PrompConfig",
    "ResidualConfig",
    "CollectorConfig",
    "EvalConfig",
    "CheckpointConfig",
    "AdaptationConfig",
    "EnvSelection",
    "VideoConfig",
    "LoggerConfig",
    "SACConfig",
    "TargetConfig",
    "DirectionalConfig",
    "SACDirectionalConfig",
    "AGENT_CONFIGS",
    "POSE_AXES",
    "bounded",
    "one_of",
    "to_dict",
]

#: The axes of a pose error, of a residual and of the controller's response: position, then rotation vector.
POSE_AXES = ("x", "y", "z", "rx", "ry", "rz")


def bounded(default: Any, *, gt: float | None = None, ge: float | None = None, lt: float | None = None,
            le: float | None = None) -> Any:  # fmt: skip
    """A numeric field with its range: ``gt < value``, ``ge <= value``, ``value < lt``, ``value <= le``."""
    return field(default=default, metadata={"bounds": (gt, ge, lt, le)})


def one_of(default: str, choices: tuple[str, ...]) -> Any:
    """A string field that must be one of ``choices``."""
    return field(default=default, metadata={"choices": choices})


def _widths(*default: int) -> Any:
    """A list of positive layer widths."""
    return field(default_factory=lambda: list(default), metadata={"widths": True})


@dataclass
class PrompConfig:
    """The ProMP over the interest object's position (paper Sec. III-B, IV-A: 10 basis functions).

    ``num_basis="auto"`` picks the count by held-out log-likelihood over ``num_basis_candidates``.
    """

    num_basis: Any = 10
    num_basis_candidates: list[int] = field(default_factory=lambda: [4, 6, 8, 10, 12, 15, 20])

    def check(self) -> list[tuple[str, str]]:
        errors = []
        nb = self.num_basis
        if nb != "auto" and (isinstance(nb, bool) or not isinstance(nb, int) or nb < 2):
            errors.append(("num_basis", f"expected an integer >= 2 or 'auto', got {nb!r}"))
        cands = self.num_basis_candidates
        if not cands or any(c < 2 for c in cands):
            errors.append(
                ("num_basis_candidates", f"expected a non-empty list of integers >= 2, got {cands}")
            )
        return errors


@dataclass
class ResidualConfig:
    """The residual stack (paper Sec. III-D to III-F) and the agent's observation units.

    The residual is ``[-1, 1]^6`` scaled to ``max_delta_pos`` (metres per axis) and ``max_delta_rot``
    (radians per axis-angle coordinate). The agent sees ``(ee_pose - ee goal pose) / scale``: positions in
    units of ``obs_position_scale`` metres per axis, quaternion components in units of
    ``obs_orientation_scale``.
    """

    max_delta_pos: float = bounded(0.015, gt=0.0)
    max_delta_rot: float = bounded(0.122, gt=0.0, lt=math.pi)
    nominal_steps: int = bounded(80, ge=1)  # policy steps over which the ProMP phase runs 0 -> 1
    cond_std: float = bounded(0.001, gt=0.0)  # metres, std of the conditioning on the observed start
    include_phase: bool = True  # observation = ee_pose (7) + phase (1)
    obs_position_scale: list[float] = field(default_factory=lambda: [0.01, 0.01, 0.01])  # x, y, z
    obs_orientation_scale: float = bounded(0.01, gt=0.0)

    def check(self) -> list[tuple[str, str]]:
        scale = self.obs_position_scale
        if len(scale) != 3 or not all(v > 0 for v in scale):
            return [("obs_position_scale", f"expected 3 numbers > 0 (x, y, z), got {scale}")]
        return []


@dataclass
class CollectorConfig:
    frames_per_batch: int = bounded(50, ge=1)  # frames collected between learning phases


@dataclass
class EvalConfig:
    """The deterministic policy on ``episodes`` fixed starts (``seed``) every ``every_frames`` frames."""

    every_frames: int = bounded(500, ge=1)
    episodes: int = bounded(10, ge=1)
    # the final policy on new starts, drawn from new_seed (no tuning looks at them): the run's result
    new_starts: int = bounded(40, ge=0)  # 0: none
    new_seed: int = bounded(7000, ge=0)
    seed: int = bounded(1000, ge=0)
    video: bool = True  # MP4 of the final policy on the first eval start
    # episodes run at once, a SerialEnv under the transforms (env=ubongo; 1: one after the other)
    batch: int = bounded(10, ge=1)
    # env=ubongo on the CPU: the evaluations in a worker process beside the training (training.background)
    background: bool = True


@dataclass
class CheckpointConfig:
    every_frames: int = bounded(2000, ge=0)  # atomic checkpoint.pt in the run dir; 0 disables
    keep_replay: bool = True  # store the replay buffer contents in the checkpoint


#: The gate of the default adaptation (``conf/adaptation/variance.yaml``).
DEFAULT_GATE = {"_target_": "torchrl_residual.transforms.VarianceGate", "eps": 0.002}


@dataclass
class AdaptationConfig:
    """The adaptation strategy: a gate (``_target_`` and its arguments, built by Hydra's ``instantiate``)."""

    name: str = "variance"
    learn: bool = True  # false: the nominal alone, evaluated only
    gate: Any = None  # None: DEFAULT_GATE

    def check(self) -> list[tuple[str, str]]:
        if not self.name:
            return [("name", "expected a name, got ''")]
        if not isinstance(self.gate, Mapping) or not isinstance(self.gate.get("_target_"), str):
            return [("gate", f"expected a mapping with a _target_ class path, got {self.gate!r}")]
        return []


@dataclass
class VideoConfig:
    height: int = bounded(240, ge=16)
    width: int = bounded(320, ge=16)


@dataclass
class EnvSelection:
    """The base env: ``ubongo`` (the MuJoCo Panda on the insertion task ``task``; ``config`` goes over the
    task's config, :meth:`~torchrl_residual.envs.scene.tasks.InsertionTask.config`),
    ``toy`` (the physics-free ``PoseLagEnv``; ``config`` is its keyword arguments), or ``custom``: your own
    TorchRL env, built by the ``make`` node (Hydra ``_target_``, called without arguments, then seeded), with
    the nominal built by the ``nominal`` node (a ``TensorDictModule`` writing ``nominal_key``), composed by
    ``ResidualAction`` (``a = alpha a_nom + beta residual_scale a_res``). The ProMP nominal, the pose
    composition and the grasp belong to ``ubongo`` and ``toy``."""

    name: str = one_of("ubongo", ("ubongo", "toy", "custom"))
    task: str = "screw"  # ubongo: a task of envs.scene.tasks.TASKS (its scene, starts, demos)
    config: dict[str, Any] = field(default_factory=dict)  # keys missing here keep their defaults
    video: Optional[VideoConfig] = field(default_factory=VideoConfig)  # noqa: UP045 (OmegaConf)
    make: Optional[dict[str, Any]] = None  # noqa: UP045 (OmegaConf); custom: the base env factory (_target_)
    nominal: Optional[dict[str, Any]] = None  # noqa: UP045 (OmegaConf); custom: the nominal module factory (_target_)
    nominal_key: str = "nominal_action"  # custom: the key the nominal module writes
    residual_scale: Any = 1.0  # custom: s, a number or one per action dimension
    policy_obs_keys: Optional[list[str]] = None  # noqa: UP045 (OmegaConf); custom: the agent's observation; None: the env's own
    max_steps: Optional[int] = bounded(None, ge=1)  # noqa: UP045 (OmegaConf); custom: the episode length (a StepCounter)

    def check(self) -> list[tuple[str, str]]:
        custom = ("make", "nominal")
        if self.name == "ubongo":
            from torchrl_residual.envs.scene.tasks import TASKS

            if self.task not in TASKS:
                return [("task", f"unknown task {self.task!r}; known tasks: {sorted(TASKS)}")]
        elif self.task != "screw":
            return [("task", f"is for env=ubongo only, got env={self.name}")]
        if self.name != "custom":
            return [(k, "is for env=custom only") for k in custom if getattr(self, k) is not None]
        errors = []
        for key in custom:
            node = getattr(self, key)
            if not isinstance(node, dict) or not node.get("_target_") or node.get("_target_") == "???":
                errors.append((key, f"env=custom needs env.{key}._target_ (a factory), got {node!r}"))
        if self.max_steps is None:
            errors.append(("max_steps", "env=custom needs the episode length in policy steps"))
        return errors


@dataclass
class LoggerConfig:
    backend: str = one_of("wandb", ("wandb", "csv", "none"))
    mode: str = one_of("offline", ("offline", "online", "disabled"))  # W&B: offline needs no account
    project: str = "torchrl-residual"


@dataclass
class SACConfig:
    """SAC as in the paper (Sec. IV-A): 2 x 128 ReLU actor and critics, learned entropy weight, Adam 3e-4,
    discount 0.99, batch 100, 100 uniform random frames before the first update, one update per frame."""

    name: str = "sac"
    hidden: list[int] = _widths(128, 128)
    gamma: float = bounded(0.99, ge=0.0, lt=1.0)
    tau: float = bounded(0.005, gt=0.0, le=1.0)  # Polyak factor of the target critics
    alpha_init: float = bounded(1.0, gt=0.0)
    fixed_alpha: bool = False  # keep alpha at alpha_init (no entropy-weight loss)
    lr: float = bounded(3e-4, gt=0.0)  # Adam, actor, critics and entropy weight
    batch_size: int = bounded(100, ge=1)
    buffer_size: int = bounded(20_000, ge=1)  # replay capacity; a run's total_frames must fit in it
    init_random_frames: int = bounded(100, ge=0)
    updates_per_frame: float = bounded(1.0, gt=0.0)
    init_scale: float = bounded(1.0, gt=1e-4)  # the initial policy std before the tanh
    init_weight: float = bounded(1e-3, ge=0.0)  # last actor layer ~ U(-w, w), zero bias: mean ~ 0
    target_entropy: Any = "auto"  # "auto" = minus the action dimension, or a number
    # torch.compile the SACLoss forward: 18-53 s of compiling at the first updates, then a CPU update in about
    # 0.6 of the time; its random draws are not eager PyTorch's, so a run is another draw (training/sac.py)
    compile: bool = False

    def check(self) -> list[tuple[str, str]]:
        errors = []
        if self.buffer_size < self.batch_size:
            errors.append(
                ("buffer_size", f"must be >= agent.batch_size ({self.batch_size}), got {self.buffer_size}")
            )
        te = self.target_entropy
        if te != "auto" and (
            isinstance(te, bool) or not isinstance(te, (int, float)) or not math.isfinite(te)
        ):
            errors.append(("target_entropy", f"expected 'auto' or a number, got {te!r}"))
        return errors


@dataclass
class TargetConfig:
    """The directional target of a step (:func:`~torchrl_residual.training.directional.directional_target`):
    the set-point the env received, moved by ``G e``, the pose error to ``reference`` ``lead`` steps later
    times the gains ``G = gain / response`` (a damped Newton step through the controller's measured response),
    mapped back through the gate's composition to a residual. On the axes of ``follow_nominal`` (z by default)
    the error is the end-effector's to the nominal pose instead, so that the descent keeps the demonstrations'
    timing (``docs/learners.md``).

    ``response`` is the fraction of a set-point step that the pose shows ``lead`` steps later, per axis
    (x, y, z, then rotations about x, y, z). By default (``"estimate"``) both are fitted to the learner's own
    episodes after each one (:mod:`~torchrl_residual.training.response`), so another piece, board place or
    env needs no measurement first; numbers fix them instead (the step-response tool's on the default task:
    ``lead=5``, ``response=[0.24, 0.57, 0.49, 0.1, 0.17, 0.17]``, ``docs/learners.md``). Each gain is at most
    ``max_gain``.
    """

    reference: str = one_of("interest_goal", ("interest_goal", "ee_goal", "ee_nominal"))
    # axes whose error is the end-effector's to the nominal pose instead of to the reference: the
    # demonstrations' timing along them (z: the descent); the others aim at the reference
    follow_nominal: list[str] = field(default_factory=lambda: ["z"])
    lead: Any = "estimate"  # d: steps between a set-point change and the error it answers, or a number
    gain: float = bounded(1.0, gt=0.0)  # L: 1 is a full Newton step
    response: Any = "estimate"  # r(d) per axis, or 6 numbers (the step response tool's)
    max_gain: float = bounded(10.0, gt=0.0)  # the largest G per axis (an axis the set-point barely moves)
    keep_episodes: int = bounded(60, ge=1)  # the targets of the last N episodes are regressed on
    # from_reward: the interest object's unobserved offset (a grasp error) fit to the rewards | none
    interest_offset: str = one_of("from_reward", ("from_reward", "none"))

    def check(self) -> list[tuple[str, str]]:
        r = self.response
        if r != "estimate" and (
            isinstance(r, str) or not hasattr(r, "__len__") or len(r) != 6
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in r)
        ):  # fmt: skip
            return [("response", f"expected 'estimate' or 6 numbers > 0, got {r!r}")]
        d = self.lead
        if d != "estimate" and (isinstance(d, bool) or not isinstance(d, int) or d < 0):
            return [("lead", f"expected 'estimate' or an integer >= 0, got {d!r}")]
        axes = list(self.follow_nominal)
        if any(a not in POSE_AXES for a in axes) or len(set(axes)) != len(axes):
            return [("follow_nominal", f"expected distinct axes of {list(POSE_AXES)}, got {axes!r}")]
        if self.interest_offset == "from_reward" and self.reference != "interest_goal":
            return [("interest_offset", f"'from_reward' corrects the interest pose: needs reference="
                     f"interest_goal, got {self.reference!r}")]  # fmt: skip
        return []


@dataclass
class DirectionalConfig:
    """The directional residual learner: a feedback policy regressed onto the directional targets of the
    last episodes, exploring with Gaussian noise on the residual. The evaluated (deployed) policy is a
    running average of the refit ones: after each episode its weights move by ``average`` towards them
    (1: the refit policy itself)."""

    name: str = "directional"
    hidden: list[int] = _widths(128, 128)
    lr: float = bounded(1e-3, gt=0.0)  # Adam
    updates_per_episode: int = bounded(50, ge=1)  # Adam steps after each episode (docs/learners.md)
    batch_size: int = bounded(256, ge=1)
    noise: float = bounded(0.1, ge=0.0)  # std of the exploration noise on the residual in [-1, 1]
    average: float = bounded(0.3, gt=0.0, le=1.0)  # the evaluated policy's step towards the refit one
    target: TargetConfig = field(default_factory=TargetConfig)


@dataclass
class SACDirectionalConfig(SACConfig):
    """The paper's SAC with the directional term ``weight ||tanh(loc(s)) - a*(s)||^2`` in the actor loss, the
    default learner: the term dominates (the critic's action gradient carries little here) and exploration is
    bounded to a fixed small entropy weight and the directional learner's noise level."""

    name: str = "sac_directional"
    weight: float = bounded(1000.0, ge=0.0)  # lambda
    lr: float = bounded(1e-3, gt=0.0)
    alpha_init: float = bounded(0.001, gt=0.0)
    fixed_alpha: bool = True
    init_scale: float = bounded(0.1, gt=1e-4)
    init_random_frames: int = bounded(0, ge=0)
    updates_per_frame: float = bounded(0.25, gt=0.0)  # one SAC update per 4 frames (docs/learners.md)
    target: TargetConfig = field(default_factory=TargetConfig)


#: The learner configurations by ``agent.name``.
AGENT_CONFIGS: dict[str, type] = {
    "sac": SACConfig,
    "directional": DirectionalConfig,
    "sac_directional": SACDirectionalConfig,
}


@dataclass
class TrainConfig:
    """One training run (``python train.py``); the groups are the dataclasses above."""

    seed: int = bounded(0, ge=0)
    total_frames: int = bounded(6000, ge=0)  # policy steps of one trial; 100 per episode
    resume: bool = False  # continue from <run dir>/checkpoint.pt
    demos: Optional[str] = None  # noqa: UP045 (OmegaConf); None: the shipped default demonstrations
    num_threads: int = bounded(1, ge=1)  # torch.set_num_threads
    device: str = (
        "cpu"  # networks, losses, replay and updates (cpu, cuda, cuda:N, mps); MuJoCo runs on the CPU
    )
    progress: bool = True  # tqdm progress bar
    promp: PrompConfig = field(default_factory=PrompConfig)
    residual: ResidualConfig = field(default_factory=ResidualConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    adaptation: AdaptationConfig = field(default_factory=AdaptationConfig)
    env: EnvSelection = field(default_factory=EnvSelection)
    agent: Any = None  # the learner's dataclass (AGENT_CONFIGS), chosen by agent.name
    logger: LoggerConfig = field(default_factory=LoggerConfig)


def register_configs() -> None:
    """Register :class:`TrainConfig` in Hydra's ConfigStore as ``train_schema`` (``conf/config.yaml``'s base).

    The ``agent`` group is typed by :func:`validate_config`, which picks the learner's dataclass by name.
    """
    ConfigStore.instance().store(name="train_schema", node=TrainConfig)


register_configs()


def to_dict(cfg: TrainConfig) -> dict[str, Any]:
    """The plain nested dict of ``cfg`` (for ``summary.json``, W&B and checkpoints)."""
    return dataclasses.asdict(cfg)
