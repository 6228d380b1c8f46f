r"""The directional residual learner: a feedback policy regressed onto the directional targets.

SAC learns the residual from the scalar return, in which one 0.1 s decision moves about 0.1 % of Q
(``docs/training-notes.md``). :class:`DirectionalLearner` learns it from the pose error the env observes
instead: after each finished episode it regresses ``pi(observation)`` onto the directional targets of the
last episodes (:mod:`~torchrl_residual.training.targets`), an iterative learning controller in the state.
"""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.data import TensorSpec
from torchrl.modules import MLP, AdditiveGaussianModule

from .config import DirectionalConfig
from .modules import TensorModule
from .targets import DirectionalTargets, directional_target, pose_error

__all__ = ["pose_error", "directional_target", "DirectionalTargets", "DirectionalLearner"]


class _TanhMLP(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: list[int]):
        super().__init__()
        self.mlp = MLP(in_features=obs_dim, out_features=act_dim, num_cells=hidden, activation_class=nn.ReLU)
        with torch.no_grad():  # the zero residual at the start: the nominal
            self.mlp[-1].weight.zero_()
            self.mlp[-1].bias.zero_()

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.mlp(observation))  # [*B, A] in (-1, 1)


class DirectionalLearner:
    """A feedback residual ``pi(observation)`` regressed onto the directional targets of the last episodes.

    After each finished episode, ``cfg.updates_per_episode`` Adam steps on batches of the stored targets
    minimise ``mean(weight * ||pi(s) - a*||^2)``, and the evaluated policy's weights move by
    ``cfg.average`` towards ``pi``'s (a Polyak average over refits: one refit moves ``pi`` a lot). The
    averaged policy acts: the collector runs it plus Gaussian noise of std ``cfg.noise`` (TorchRL's
    :class:`~torchrl.modules.AdditiveGaussianModule`, clipped to the residual box), the evaluation without.

    Args:
        cfg: the learner's config.
        obs_dim: the width of the agent's ``observation``.
        action_spec: the residual action spec (``[-1, 1]^6``).
        max_delta: the residual range per axis ``[6]`` (metres, radians).
        goal, ee_goal: the interest object's and the end-effector's goal poses ``[7]``.
        device: where the policy and its regression live (the targets are kept on the CPU and each sampled
            batch is moved here).
        reward_model: the env's reward of true interest poses (:class:`DirectionalTargets`).
    """

    init_random_frames = 0

    def __init__(
        self, cfg: DirectionalConfig, obs_dim: int, action_spec: TensorSpec, max_delta, goal, ee_goal,
        device: torch.device | str = "cpu", reward_model=None,
    ):  # fmt: skip
        self.cfg, self.device = cfg, torch.device(device)
        act_dim = action_spec.shape[-1]
        self.actor = TensorModule(_TanhMLP(obs_dim, act_dim, cfg.hidden), ["observation"], ["action"])
        self.actor.to(self.device)
        noise = AdditiveGaussianModule(
            action_spec.to(self.device),
            sigma_init=cfg.noise,
            sigma_end=cfg.noise,
            safe=True,
            device=self.device,
        )
        self.eval_policy = copy.deepcopy(self.actor) if cfg.average < 1.0 else self.actor  # the average
        self.policy = TensorDictSequential(self.eval_policy, noise)  # the average explores, pi is refit
        # foreach: the multi-tensor Adam, the same update with less per-step overhead on the CPU
        self.optimizer = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr, foreach=True)
        self.targets = DirectionalTargets(cfg.target, max_delta, goal, ee_goal, reward_model)

    def learn(self, data: TensorDictBase, frames: int) -> dict[str, float]:
        """Store the targets of the episodes ``data [T]`` finishes, then regress once per finished episode."""
        finished = self.targets.add(data)
        if finished == 0 or len(self.targets) == 0:
            return {}
        n, size = finished * self.cfg.updates_per_episode, self.cfg.batch_size
        # the n batches in one draw: the same indices as n draws of one batch, at one sampling call's cost
        batches = self.targets.sample(n * size).reshape(n, size).to(self.device)
        observation, target, weight = batches["observation"], batches["target"], batches["weight"]
        for i in range(n):
            error = self.actor.module(observation[i]) - target[i]  # [B, 6]
            loss = (weight[i] * error.pow(2).sum(-1)).mean()
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
        if self.eval_policy is not self.actor:
            with torch.no_grad():
                for averaged, live in zip(self.eval_policy.parameters(), self.actor.parameters()):
                    averaged.lerp_(live, 1.0 - (1.0 - self.cfg.average) ** finished)
        return {
            "loss_directional": loss.item(),
            "stored_targets": float(len(self.targets)),
            **self.targets.metrics(),
        }

    def state_dict(self, keep_replay: bool = True) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "eval_policy": self.eval_policy.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "targets": self.targets.state_dict() if keep_replay else None,
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.eval_policy.load_state_dict(state["eval_policy"])
        self.optimizer.load_state_dict(state["optimizer"])
        if state.get("targets") is not None:
            self.targets.load_state_dict(state["targets"])
