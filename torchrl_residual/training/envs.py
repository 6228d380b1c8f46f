"""Building the residual training env from the config: demonstrations -> ProMP -> nominal -> gate -> env.

The paper's pipeline (Sec. III-D to III-F, IV-A): the ProMP over the interest object's position in the
target frame and the average orientation are fitted to the demonstrations (10 basis functions, or a
grid search by held-out log-likelihood with ``promp.num_basis=auto``); the env
(:func:`torchrl_residual.envs.make_env`) is stacked with :class:`~torchrl_residual.transforms.ProMPNominal`,
the adaptation's gate (``adaptation.gate``, instantiated by Hydra) and
:class:`~torchrl_residual.transforms.PoseComposition` by
:func:`~torchrl_residual.transforms.make_residual_env`.

``env.name=toy`` swaps the MuJoCo env for the physics-free :class:`torchrl_residual.testing.PoseLagEnv`
with synthetic demonstrations (smoke tests of the training loop). ``env.name=custom`` trains on any TorchRL
env: ``env.make`` builds it, ``env.nominal`` builds the nominal module, wrapped in
:class:`~torchrl_residual.transforms.NominalPolicy` and composed by
:class:`~torchrl_residual.transforms.ResidualAction`; there is no ProMP (:func:`fit_nominal` returns
``None``).
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from typing import Any

import torch
from hydra.utils import instantiate
from torchrl.envs import ObservationNorm

from torchrl_residual.geometry import pose_compose

from .config import TrainConfig
from .validation import UsageError

__all__ = [
    "NominalModel",
    "fit_nominal",
    "make_training_env",
    "innermost_env",
    "grasp_pose",
    "goal_frames",
    "residual_range",
]


@dataclass
class NominalModel:
    """The fitted nominal: position ProMP, average orientation, the demonstrations and the basis count."""

    promp: Any
    orientation: Any
    positions: list[torch.Tensor]
    quaternions: list[torch.Tensor]
    num_basis: int
    basis_scores: dict[int, float] | None = None


def _demonstrations(cfg: TrainConfig) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    if cfg.env.name == "toy" and cfg.demos is None:
        from torchrl_residual.testing import synthetic_demos

        return synthetic_demos()
    from torchrl_residual.demos import load_demonstrations

    if cfg.demos is None:  # the task's shipped set, or its recording (made once, then cached)
        from torchrl_residual.envs.scene.tasks import task_demonstrations

        try:
            path = task_demonstrations(cfg.env.task, key="env.task")
        except ValueError as err:
            raise UsageError(str(err)) from None
    else:
        path = cfg.demos
    if not os.path.exists(path):
        raise UsageError(f"demos: no such file or directory {str(path)!r}")
    try:
        demos = load_demonstrations(path)
    except ValueError as err:  # a user's file: the usage-error path, naming the key and the file
        raise UsageError(f"demos: {err}") from None
    return [d.position for d in demos], [d.quaternion for d in demos]


def fit_nominal(cfg: TrainConfig) -> NominalModel | None:
    """Fit the ProMP and the orientation mean to the configured demonstrations (paper Sec. III-B, IV-A);
    ``None`` for ``env=custom``, whose nominal is the user's module."""
    from torchrl_residual.promp import OrientationMean, ProMP

    if cfg.env.name == "custom":
        return None
    positions, quaternions = _demonstrations(cfg)
    num_basis, scores = cfg.promp.num_basis, None
    if num_basis == "auto":
        shortest = min(p.shape[0] for p in positions)
        candidates = [n for n in cfg.promp.num_basis_candidates if n < shortest]
        if not candidates:
            raise ValueError(
                f"promp.num_basis_candidates: every candidate needs fewer bases than the shortest "
                f"demonstration ({shortest} samples)"
            )
        num_basis, scores = ProMP.select_num_basis(positions, candidates)
    promp = ProMP.fit(positions, num_basis=num_basis)
    orientation = OrientationMean.fit(quaternions)
    return NominalModel(promp, orientation, positions, quaternions, int(num_basis), scores)


def _base_env(cfg: TrainConfig, seed: int, from_pixels: bool):
    if cfg.env.name == "toy":
        from torchrl_residual.testing import PoseLagEnv

        try:
            return PoseLagEnv(seed=seed, **cfg.env.config)
        except TypeError as err:
            raise UsageError(f"env.config: {err}") from err
    from torchrl_residual.envs import make_env

    kwargs = {}
    if from_pixels and cfg.env.video is not None:
        kwargs["render_kwargs"] = {"height": cfg.env.video.height, "width": cfg.env.video.width}
    return make_env(cfg.env.config, seed=seed, task=cfg.env.task, **kwargs)


def _custom_env(cfg: TrainConfig, seed: int):
    """``env=custom``: the user's env and nominal module, the adaptation's gate, ``ResidualAction``."""
    from torchrl_residual.transforms import NominalPolicy, ResidualAction, make_residual_env

    e = cfg.env
    base = instantiate(e.make)
    nominal = NominalPolicy(instantiate(e.nominal), out_key=e.nominal_key)
    env = make_residual_env(
        base,
        nominal,
        instantiate(cfg.adaptation.gate),
        ResidualAction(nominal_key=e.nominal_key, scale=e.residual_scale),
        policy_obs_keys=e.policy_obs_keys,
        max_steps=e.max_steps,
    )
    env.set_seed(seed)
    return env


def make_training_env(
    cfg: TrainConfig, nominal: NominalModel | None, seed: int, *, video: bool = False,
    batch: int | None = None,
):  # fmt: skip
    """The residual env: base env seeded with ``seed``, ProMP nominal, the adaptation's gate, composition.

    ``batch=N`` (``env=ubongo`` only) builds it over a TorchRL ``SerialEnv`` of ``N`` Ubongo envs, the
    transforms on top: a batched evaluation runs the policy and the transforms once per step for ``N``
    episodes (:func:`~torchrl_residual.training.evaluation.evaluate`).

    Returns:
        a ``TransformedEnv`` whose agent-side action is the 6-D residual and whose ``observation`` is
        ``ee_pose`` (+ ``phase`` with ``residual.include_phase``), normalised around the end-effector's goal;
        for ``env=custom`` the action is the env's own shape in ``[-1, 1]`` and the observation
        ``env.policy_obs_keys``.
    """
    from torchrl_residual.transforms import PoseComposition, ProMPNominal, make_residual_env

    if cfg.env.name == "custom":
        return _custom_env(cfg, seed)
    res = cfg.residual
    if batch is None:
        base = one = _base_env(cfg, seed, from_pixels=video)
    else:
        base, one = _batched_base_env(cfg, seed, batch)
    prompnominal = ProMPNominal(
        nominal.promp,
        nominal.orientation,
        grasp=grasp_pose(one),
        nominal_steps=res.nominal_steps,
        cond_std=res.cond_std,
    )
    env = make_residual_env(
        base,
        prompnominal,
        instantiate(cfg.adaptation.gate),
        PoseComposition(max_delta_pos=res.max_delta_pos, max_delta_rot=res.max_delta_rot),
        policy_obs_keys=("ee_pose",),
        include_phase=res.include_phase,
    )
    _, ee_goal, pose_scale = goal_frames(one, res.obs_position_scale, res.obs_orientation_scale)
    loc, scale = ee_goal, pose_scale
    if res.include_phase:  # the phase is seen as it is
        loc, scale = torch.cat([loc, torch.zeros(1)]), torch.cat([scale, torch.ones(1)])
    env.append_transform(ObservationNorm(loc=loc, scale=scale, in_keys=["observation"], standard_normal=True))
    env.set_seed(seed)
    return env


def _batched_base_env(cfg: TrainConfig, seed: int, batch: int):
    """A started ``SerialEnv`` of ``batch`` Ubongo envs and its first env (for the grasp and the goal)."""
    from torchrl.envs import SerialEnv

    if cfg.env.name != "ubongo":
        raise ValueError(f"batch: a batched residual env needs env=ubongo, got env={cfg.env.name}")
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch: expected a positive integer, got {batch!r}")
    base = SerialEnv(batch, functools.partial(_base_env, cfg, seed, False))
    base.start()
    return base, base._envs[0]


def grasp_pose(base) -> torch.Tensor | None:
    """The grasp ``X_IE`` ``[7]`` the base env's nominal uses (Ubongo: ``grasp_pose``; toy: ``grasp``)."""
    grasp = getattr(base, "grasp_pose", None)
    if grasp is None:
        grasp = getattr(base, "grasp", None)
    return None if grasp is None else torch.as_tensor(grasp, dtype=torch.float32)


def residual_range(res) -> torch.Tensor:
    """The residual's range per axis ``[6]``: ``max_delta_pos`` x 3, then ``max_delta_rot`` x 3."""
    return torch.tensor([res.max_delta_pos] * 3 + [res.max_delta_rot] * 3)


def goal_frames(
    base, position_scale: list[float], orientation_scale: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The interest object's goal in T, the end-effector's goal ``X_TI_goal X_IE`` and the pose scales
    ``[position_scale (x, y, z), 4 x orientation_scale]``, each ``[7]``.

    The paper's state is the 7-D end-effector pose in T (metres, unit quaternion); the corrections that
    decide an insertion are millimetres and degrees, input differences of 1e-3 that a freshly initialised
    MLP barely resolves, so the agent sees ``(ee_pose - ee_goal) / scale`` instead (same information).
    """
    goal = getattr(base, "goal_pose", None)
    identity = torch.tensor([0, 0, 0, 1, 0, 0, 0.0])
    goal = identity if goal is None else torch.as_tensor(goal, dtype=torch.float32)
    grasp = grasp_pose(base)
    ee_goal = goal if grasp is None else pose_compose(goal, grasp)
    scale = torch.tensor([float(v) for v in position_scale] + [float(orientation_scale)] * 4)
    return goal, ee_goal, scale


def innermost_env(env):
    """The env under every ``TransformedEnv`` layer (the Ubongo or toy env itself)."""
    while hasattr(env, "base_env"):
        env = env.base_env
    return env
