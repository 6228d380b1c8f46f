"""The learners the training loop can run, selected by ``agent.name``.

A learner is what the loop needs from a residual learning method:

* ``policy``: the behaviour policy the TorchRL ``Collector`` runs (it explores);
* ``eval_policy``: the deterministic policy that is evaluated, recorded and checkpointed;
* ``init_random_frames``: frames of uniform random residuals before the policy acts;
* ``learn(data, frames) -> metrics``: learn from one collected batch ``[T]`` (``frames`` counts all so far);
* ``state_dict(keep_replay)`` / ``load_state_dict(state)``: everything needed to continue the run.
"""

from __future__ import annotations

from typing import Protocol

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

from .config import TrainConfig

__all__ = ["Learner", "make_learner"]


class Learner(Protocol):
    policy: TensorDictModuleBase
    eval_policy: TensorDictModuleBase
    init_random_frames: int

    def learn(self, data: TensorDictBase, frames: int) -> dict[str, float]: ...

    def state_dict(self, keep_replay: bool = True) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


def make_learner(cfg: TrainConfig, env: EnvBase) -> Learner:
    """The learner of ``cfg.agent`` for the residual training env ``env``."""
    from .devices import resolve_device
    from .directional import DirectionalLearner
    from .envs import goal_frames, innermost_env, residual_range
    from .sac import SACDirectionalLearner, SACLearner

    obs_dim = env.observation_spec["observation"].shape[-1]
    action_spec = env.full_action_spec_unbatched["action"]
    device = resolve_device(cfg.device)
    if cfg.agent.name == "sac":
        return SACLearner(cfg.agent, obs_dim, action_spec, device)
    res, max_delta = cfg.residual, residual_range(cfg.residual)
    base = innermost_env(env)
    goal, ee_goal, _ = goal_frames(base, res.obs_position_scale, res.obs_orientation_scale)
    reward_model = getattr(base, "interest_reward", None)  # the reward of a true interest pose
    if cfg.agent.name == "directional":
        return DirectionalLearner(
            cfg.agent, obs_dim, action_spec, max_delta, goal, ee_goal, device, reward_model
        )
    if cfg.agent.name == "sac_directional":
        return SACDirectionalLearner(
            cfg.agent, obs_dim, action_spec, max_delta, goal, ee_goal, device, reward_model
        )
    raise ValueError(f"agent.name: no learner {cfg.agent.name!r}")
