"""Building the residual training env from the config: demonstrations -> ProMP -> nominal -> gate -> env.

The paper's pipeline (Sec. III-D to III-F, IV-A): the ProMP over the interest object's position in the
target frame and the average orientation are fitted to the demonstrations (10 basis functions, or a
grid search by held-out log-likelihood with ``promp.num_basis=auto``); the env
(:func:`torchrl_residual.envs.make_env`) is stacked with :class:`~torchrl_residual.transforms.ProMPNominal`,
the adaptation's gate (``adaptation.gate``, instantiated by Hydra) and
:class:`~torchrl_residual.transforms.PoseComposition` by
:func:`~torchrl_residual.transforms.make_residual_env`.

``env.name=toy`` swaps the MuJoCo env for the physics-free :class:`torchrl_residual.testing.PoseLagEnv`
with synthetic demonstrations (smoke tests of the training loop).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from hydra.utils import instantiate
from torchrl.envs import CatTensors, ObservationNorm

from torchrl_residual.geometry import pose_compose

__all__ = ["NominalModel", "fit_nominal", "make_training_env", "reward_potential", "innermost_env"]


@dataclass
class NominalModel:
    """The fitted nominal: position ProMP, average orientation, the demonstrations and the basis count."""

    promp: Any
    orientation: Any
    positions: list[torch.Tensor]
    quaternions: list[torch.Tensor]
    num_basis: int
    basis_scores: dict[int, float] | None = None


def _demonstrations(cfg: dict) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    if cfg["env"]["name"] == "toy" and cfg["demos"] is None:
        from torchrl_residual.testing import synthetic_demos

        return synthetic_demos()
    from torchrl_residual.demos import DEFAULT_DEMOS, load_demonstrations

    path = DEFAULT_DEMOS if cfg["demos"] is None else cfg["demos"]
    if not os.path.exists(path):
        raise ValueError(f"demos: no such file or directory {str(path)!r}")
    demos = load_demonstrations(path)
    return [d.position for d in demos], [d.quaternion for d in demos]


def fit_nominal(cfg: dict) -> NominalModel:
    """Fit the ProMP and the orientation mean to the configured demonstrations (paper Sec. III-B, IV-A)."""
    from torchrl_residual.promp import OrientationMean, ProMP

    positions, quaternions = _demonstrations(cfg)
    num_basis, scores = cfg["promp"]["num_basis"], None
    if num_basis == "auto":
        candidates = cfg["promp"]["num_basis_candidates"]
        shortest = min(p.shape[0] for p in positions)
        candidates = [n for n in candidates if n < shortest]
        if not candidates:
            raise ValueError(
                f"promp.num_basis_candidates: every candidate needs fewer bases than the shortest "
                f"demonstration ({shortest} samples)"
            )
        num_basis, scores = ProMP.select_num_basis(positions, candidates)
    promp = ProMP.fit(positions, num_basis=num_basis)
    orientation = OrientationMean.fit(quaternions)
    return NominalModel(promp, orientation, positions, quaternions, int(num_basis), scores)


def _base_env(cfg: dict, seed: int, from_pixels: bool):
    name, env_cfg = cfg["env"]["name"], dict(cfg["env"].get("config") or {})
    if name == "toy":
        from torchrl_residual.testing import PoseLagEnv

        return PoseLagEnv(seed=seed, **env_cfg)
    from torchrl_residual.envs import make_env

    kwargs = {}
    if cfg["agent"].get("privileged_critic"):
        kwargs["privileged"] = True
    video = cfg["env"].get("video")
    if from_pixels and video:
        kwargs["render_kwargs"] = {"height": int(video["height"]), "width": int(video["width"])}
    return make_env(env_cfg, seed=seed, **kwargs)


def make_training_env(cfg: dict, nominal: NominalModel, seed: int, *, video: bool = False):
    """The residual env: base env seeded with ``seed``, ProMP nominal, the adaptation's gate, composition.

    Returns:
        a ``TransformedEnv`` whose agent-side action is the 6-D residual and whose ``observation`` is
        ``ee_pose`` (+ ``phase`` with ``residual.include_phase``).
    """
    from torchrl.envs import TransformedEnv

    from torchrl_residual.transforms import (
        IntegratedResidual,
        PoseComposition,
        PoseDelta,
        ProMPNominal,
        make_residual_env,
    )

    res = cfg["residual"]
    base = _base_env(cfg, seed, from_pixels=video)
    grasp = getattr(base, "grasp_pose", None)
    if grasp is None:
        grasp = getattr(base, "grasp", None)
    prompnominal = ProMPNominal(
        nominal.promp,
        nominal.orientation,
        grasp=None if grasp is None else torch.as_tensor(grasp, dtype=torch.float32),
        nominal_steps=int(res["nominal_steps"]),
        cond_std=float(res["cond_std"]),
    )
    gate = instantiate(cfg["adaptation"]["gate"])
    composition = PoseComposition(
        max_delta_pos=float(res["max_delta_pos"]), max_delta_rot=float(res["max_delta_rot"])
    )
    pose_keys = ("ee_pose", *res.get("extra_obs_poses", ()))
    inner = base
    if res.get("pose_delta"):
        inner = TransformedEnv(base, PoseDelta("ee_pose", "pose_delta"))
        pose_keys = (*pose_keys, "pose_delta")
    env = make_residual_env(
        inner,
        prompnominal,
        gate,
        composition,
        policy_obs_keys=pose_keys,
        include_phase=bool(res["include_phase"]),
        integrator=None if res.get("rate") is None else IntegratedResidual(float(res["rate"])),
    )
    concat = [t for t in env.transform if isinstance(t, CatTensors)][-1]  # the agent's observation
    goal, ee_goal, pose_scale = _goal_frames(base, grasp, res)
    env.append_transform(_observation_norm(ee_goal, pose_scale, res, concat.in_keys))
    if "privileged_state" in env.observation_spec.keys():  # joint velocities, set-point in T, true interest
        loc = torch.cat([torch.zeros(7), ee_goal, goal])
        scale = torch.cat([torch.ones(7), pose_scale, pose_scale])
        env.append_transform(
            ObservationNorm(loc=loc, scale=scale, in_keys=["privileged_state"], standard_normal=True)
        )
    env.set_seed(seed)
    return env


def _goal_frames(base, grasp, res: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The interest object's goal in T, the end-effector's goal and the pose scales, each ``[7]``."""
    goal = getattr(base, "goal_pose", None)
    identity = torch.tensor([0, 0, 0, 1, 0, 0, 0.0])
    goal = identity if goal is None else torch.as_tensor(goal, dtype=torch.float32)
    ee_goal = goal if grasp is None else pose_compose(goal, torch.as_tensor(grasp, dtype=torch.float32))
    pos = res["obs_position_scale"]
    pos = [float(v) for v in pos] if isinstance(pos, (list, tuple)) else [float(pos)] * 3
    return goal, ee_goal, torch.tensor(pos + [float(res["obs_orientation_scale"])] * 4)


def _observation_norm(
    ee_goal: torch.Tensor, pose_scale: torch.Tensor, res: dict, obs_keys: list[str]
) -> ObservationNorm:
    """Affine normalisation of the agent's observation around the end-effector's goal pose.

    The paper's state is the 7-D end-effector pose in T (metres, unit quaternion); the corrections that
    decide an insertion are millimetres and degrees, i.e. input differences of 1e-3 that a freshly
    initialised MLP barely resolves. The agent sees ``(ee_pose - X_TI_goal X_IE) / scale`` instead (same
    information, inputs of order 1); the other pose blocks likewise, ``pose_delta`` in units of
    ``residual.delta_scale`` (1 mm / 1 mrad), ``phase`` and ``residual_state`` unchanged.
    """
    blocks = {  # key: (loc, scale); obs_keys in CatTensors' (sorted) order
        "ee_pose": (ee_goal, pose_scale),
        "env_action": (ee_goal, pose_scale),
        "nominal_pose": (ee_goal, pose_scale),
        "phase": (torch.zeros(1), torch.ones(1)),
        "pose_delta": (torch.zeros(6), torch.full((6,), float(res.get("delta_scale", 1e-3)))),
        "residual_state": (torch.zeros(6), torch.ones(6)),
    }
    loc = torch.cat([blocks[k][0] for k in obs_keys])
    scale = torch.cat([blocks[k][1] for k in obs_keys])
    return ObservationNorm(loc=loc, scale=scale, in_keys=["observation"], standard_normal=True)


def innermost_env(env):
    """The env under every ``TransformedEnv`` layer (the Ubongo or toy env itself)."""
    while hasattr(env, "base_env"):
        env = env.base_env
    return env


def reward_potential(cfg: dict, env) -> Callable[[torch.Tensor], torch.Tensor] | None:
    """The shaping potential of ``agent.potential_shaping`` (``None`` when it is 0).

    ``Phi(x) = k / (1 - gamma) * r(x)``: ``k`` times the discounted value of staying at the interest
    object's pose ``x`` ``[*B, 7]`` in T forever under the env's own dense reward (paper Sec. IV-A,
    :func:`~torchrl_residual.envs.task.pose_reward` with the env's weights); see
    :func:`~torchrl_residual.training.replay.potential_shaping`.

    Raises:
        ValueError: on an env without the paper's reward (the toy env).
    """
    k = float(cfg["agent"].get("potential_shaping", 0.0))
    if k == 0.0:
        return None
    base = innermost_env(env)
    weights = getattr(getattr(base, "config", None), "reward", None)
    if weights is None or not hasattr(base, "goal_pose"):
        raise ValueError("agent.potential_shaping: needs the ubongo env (its reward weights and goal pose)")
    from torchrl_residual.envs.task import pose_reward

    goal = base.goal_pose.to(torch.float32)
    scale = k / (1.0 - float(cfg["agent"]["gamma"]))
    w_p, w_q = float(weights.w_p), float(weights.w_q)
    return lambda pose: scale * pose_reward(pose, goal, w_p, w_q)
