"""``make_residual_env``: the residual stack of the paper (Sec. III-E) on top of any TorchRL env."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import CatTensors, Compose, DoubleToFloat, RewardSum, StepCounter, Transform

__all__ = ["make_residual_env"]


def _has_float64(env: EnvBase) -> bool:
    specs = [env.full_observation_spec, env.full_action_spec, env.full_reward_spec, env.full_state_spec]
    leaves = [leaf for spec in specs if spec is not None for leaf in spec.values(True, True)]
    return any(leaf.dtype == torch.float64 for leaf in leaves)


def make_residual_env(
    env: EnvBase,
    nominal: Transform,
    gate: Transform | None,
    composition: Transform,
    policy_obs_keys: Sequence[str] = ("ee_pose",),
    include_phase: bool = False,
    observation_key: str = "observation",
    phase_key: str = "phase",
    step_count_key: str = "step_count",
    max_steps: int | None = None,
    reward_sum: bool = True,
    integrator: Transform | None = None,
) -> TransformedEnv:
    """Stack nominal, gate and composition on ``env`` in the order the data flow needs.

    The order is ``[DoubleToFloat] -> [StepCounter] -> nominal -> gate -> composition ->
    CatTensors(policy_obs_keys [+ phase], observation_key, del_keys=False) -> [RewardSum]``:

    * forward transforms (nominal, gate) run before the inverse-only composition reads their outputs at
      time ``t``; the composition's inverse runs first and the others' inverses after it;
    * ``DoubleToFloat`` (added only when the env has float64 specs) comes first, so the agent and the
      transforms see float32 and its inverse, run last, hands the env its own float64 action;
    * ``StepCounter(max_steps)`` is added when the env does not write ``step_count`` itself (or when
      ``max_steps`` is given);
    * ``CatTensors`` keeps its inputs (``del_keys=False``): the composition needs the current pose.

    Args:
        env: the base env (e.g. ``torchrl_residual.envs.make_env()``), possibly batched.
        nominal: ``ProMPNominal`` or ``NominalPolicy``.
        gate: one of the gates, or ``None`` (then the composition must have ``alpha_key = beta_key = None``).
        composition: ``PoseComposition`` or ``ResidualAction``.
        policy_obs_keys: keys concatenated into the agent's observation (the paper: the 7-D ``ee_pose``).
        include_phase: append the nominal's ``phase`` to the agent's observation.
        max_steps: truncation of the added ``StepCounter``.
        reward_sum: add ``RewardSum`` (``episode_reward``).
        integrator: an :class:`~torchrl_residual.transforms.IntegratedResidual` placed right after the
            composition (its inverse runs first); its held residual joins the agent's observation.

    Raises:
        ValueError: on an empty ``policy_obs_keys`` or keys absent from the stacked env's observation spec.
    """
    if not policy_obs_keys:
        raise ValueError("make_residual_env: policy_obs_keys is empty")
    transforms: list[Transform] = []
    if _has_float64(env):
        transforms.append(DoubleToFloat())
    if max_steps is not None or step_count_key not in env.full_observation_spec.keys(True, True):
        transforms.append(StepCounter(max_steps=max_steps, step_count_key=step_count_key))
    transforms.append(nominal)
    if gate is not None:
        transforms.append(gate)
    transforms.append(composition)
    if integrator is not None:
        transforms.append(integrator)
    out = TransformedEnv(env, Compose(*transforms))
    obs_keys = list(policy_obs_keys) + ([integrator.state_key] if integrator is not None else [])
    obs_keys += [phase_key] if include_phase else []
    available = set(out.full_observation_spec.keys(True, True))
    missing = [key for key in obs_keys if key not in available]
    if missing:
        raise ValueError(
            f"make_residual_env: policy_obs_keys {missing} are not observations of the stacked env "
            f"(available: {sorted(map(str, available))})"
        )
    out.append_transform(CatTensors(in_keys=obs_keys, out_key=observation_key, del_keys=False))
    if reward_sum:
        out.append_transform(RewardSum())
    return out
