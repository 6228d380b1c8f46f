"""``make_residual_env``: the residual stack of the paper (Sec. III-E) on top of any TorchRL env."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import CatTensors, Compose, DoubleToFloat, RewardSum, StepCounter, Transform

__all__ = ["default_policy_obs_keys", "make_residual_env"]


def _has_float64(env: EnvBase) -> bool:
    specs = [env.full_observation_spec, env.full_action_spec, env.full_reward_spec, env.full_state_spec]
    leaves = [leaf for spec in specs if spec is not None for leaf in spec.values(True, True)]
    return any(leaf.dtype == torch.float64 for leaf in leaves)


def default_policy_obs_keys(env: EnvBase) -> list[str]:
    """The base env's observations an agent can take as they are: its top-level floating-point vectors.

    Left out are nested entries (e.g. a ``params`` group of constants), integer and boolean entries (step
    counters, flags) and entries that are not one vector per env (scalars, images), which ``CatTensors``
    cannot concatenate along the last dimension.

    Examples:
        >>> from torchrl_residual.testing import PoseLagEnv
        >>> default_policy_obs_keys(PoseLagEnv())  # step_count (int64) is left out
        ['ee_pose', 'interest_pose']
    """
    spec = env.full_observation_spec
    batch_dims = len(env.batch_size)
    return [
        key
        for key, leaf in spec.items()
        if isinstance(key, str)
        and not hasattr(leaf, "keys")  # a nested Composite
        and leaf.dtype.is_floating_point
        and len(leaf.shape) == batch_dims + 1
    ]


def make_residual_env(
    env: EnvBase,
    nominal: Transform,
    gate: Transform | None,
    composition: Transform,
    policy_obs_keys: Sequence[str] | None = None,
    include_phase: bool = False,
    observation_key: str = "observation",
    phase_key: str = "phase",
    step_count_key: str = "step_count",
    max_steps: int | None = None,
    reward_sum: bool = True,
) -> TransformedEnv:
    r"""Stack nominal, gate and composition on ``env`` in the order the data flow needs.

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
        env: the base env, possibly batched.
        nominal: ``ProMPNominal`` or ``NominalPolicy``.
        gate: one of the gates, or ``None`` (then the composition must have ``alpha_key = beta_key = None``).
        composition: ``PoseComposition`` or ``ResidualAction``.
        policy_obs_keys: keys concatenated into the agent's observation. ``None`` (the default) takes the
            base env's own observations, :func:`default_policy_obs_keys` (its top-level floating-point
            vectors); the paper's agent sees the 7-D ``ee_pose`` alone: pass ``("ee_pose",)``.
        include_phase: append the nominal's ``phase`` to the agent's observation.
        observation_key: where the agent's observation is written.
        phase_key: the nominal's phase key (with ``include_phase``).
        step_count_key: the step counter the nominal and the gates read.
        max_steps: truncation of the added ``StepCounter``.
        reward_sum: add ``RewardSum`` (``episode_reward``).

    Raises:
        ValueError: on an empty ``policy_obs_keys`` (or none to default to), or keys absent from the
            stacked env's observation spec.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_residual.testing import PoseLagEnv
        >>> from torchrl_residual.transforms import AlwaysOnGate, NominalPolicy, PoseComposition
        >>> def hold():  # a nominal that holds the current pose
        ...     module = TensorDictModule(torch.nn.Identity(), ["ee_pose"], ["nominal_pose"])
        ...     return NominalPolicy(module, out_key="nominal_pose")
        >>> env = make_residual_env(PoseLagEnv(), hold(), AlwaysOnGate(), PoseComposition(0.01, 0.1))
        >>> env.observation_spec["observation"].shape  # ee_pose and interest_pose, the env's own
        torch.Size([14])
        >>> env = make_residual_env(
        ...     PoseLagEnv(), hold(), AlwaysOnGate(), PoseComposition(0.01, 0.1), policy_obs_keys=("ee_pose",)
        ... )
        >>> rollout = env.rollout(3)
        >>> rollout["action"].shape, rollout["next", "env_action"].shape  # residual, composed pose
        (torch.Size([3, 6]), torch.Size([3, 7]))
    """
    if policy_obs_keys is None:
        policy_obs_keys = default_policy_obs_keys(env)
        if not policy_obs_keys:
            raise ValueError(
                "make_residual_env: policy_obs_keys: the env has no floating-point vector observation to "
                f"default to (observations: {sorted(map(str, env.full_observation_spec.keys()))}); "
                "pass policy_obs_keys"
            )
    elif not policy_obs_keys:
        raise ValueError("make_residual_env: policy_obs_keys: expected at least one key, got none")
    transforms: list[Transform] = []
    if _has_float64(env):
        transforms.append(DoubleToFloat())
    if max_steps is not None or step_count_key not in env.full_observation_spec.keys(True, True):
        transforms.append(StepCounter(max_steps=max_steps, step_count_key=step_count_key))
    transforms.append(nominal)
    if gate is not None:
        transforms.append(gate)
    transforms.append(composition)
    out = TransformedEnv(env, Compose(*transforms))
    obs_keys = list(policy_obs_keys) + ([phase_key] if include_phase else [])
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
