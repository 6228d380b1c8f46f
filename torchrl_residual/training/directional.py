r"""Residual learning from the directional task error: targets, the episode store and the learner.

SAC learns the residual from the scalar return, in which one 0.1 s decision moves about 0.1 % of Q
(``docs/training-notes.md``). The env observes more than that at every step: the end-effector's pose error
to where it should be, a direction. The impedance controller supplies the prior that turns it into a
correction: shifting the set-point moves the end-effector's equilibrium by about that shift. So each gated
step :math:`t` of a finished episode gets a *directional target*: the set-point :math:`s_t` the env received,
moved by the pose error :math:`e_{t+d}` that remained :math:`d` steps later (the controller's lag),

.. math::
    s^*_{p,t} = s_{p,t} + L_p\, e_{p,t+d}, \qquad s^*_{q,t} = \exp(L_r\, e_{r,t+d}) \circ s_{q,t},
    \qquad e_{t+d} = (r_p - c_p,\; r_q \ominus c_q)_{t+d},

with :math:`c` the end-effector pose and :math:`r` the reference (the nominal pose or the goal), mapped
back through the gate's composition (:class:`~torchrl_residual.transforms.PoseComposition`,
:math:`p = c_p + \alpha (n_p - c_p) + \beta \Delta p`, :math:`q = \exp(\beta \Delta\nu) \circ
\mathrm{slerp}(c_q, n_q, \alpha)`) at the step's own :math:`c_t, n_t, \alpha_t, \beta_t`. Where
:math:`\alpha = 1` this is :math:`a^* = a + L e / (\beta \Delta_{max})`; where :math:`\alpha = 0` (the
distance gate near the goal) the set-point is measured from the current pose. A policy regressed onto
these targets is an iterative learning controller in the state: its fixed point leaves no error.

:class:`DirectionalLearner` regresses a feedback policy ``pi(observation)`` onto the targets of the last
episodes; :class:`~torchrl_residual.training.sac.SACDirectionalLearner` adds the same targets to SAC's
actor loss.
"""

from __future__ import annotations

import collections
import copy

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.data import TensorDictReplayBuffer, TensorSpec, TensorStorage
from torchrl.modules import MLP, AdditiveGaussianModule

from torchrl_residual.geometry import (
    axis_angle_to_quat,
    pose_compose,
    quat_difference,
    quat_multiply,
    quat_normalize,
    quat_slerp,
)

from .checkpoint import tensordict_from_plain, tensordict_to_plain
from .config import DirectionalConfig, TargetConfig
from .modules import TensorModule
from .offset import fit_interest_offset, offset_pose

__all__ = ["pose_error", "directional_target", "DirectionalTargets", "DirectionalLearner"]

#: What an episode's targets are computed from.
_POSES = ("ee_pose", "interest_pose", "nominal_pose")
_EPISODE_KEYS = (
    "observation",
    "alpha",
    "beta",
    *_POSES,
    *(("next", k) for k in (*_POSES, "env_action", "done")),
)
#: What the interest object's offset is estimated from (``interest_offset="from_reward"``).
_REWARD_KEYS = (("next", "reward"), ("next", "unstable"))


def pose_error(reference: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """``(r_p - c_p, r_q ⊖ c_q)`` ``[*B, 6]`` of a reference and a pose ``[*B, 7]`` (rotation vector)."""
    rotation = quat_difference(quat_normalize(reference[..., 3:]), quat_normalize(pose[..., 3:]))
    return torch.cat([reference[..., :3] - pose[..., :3], rotation], -1)


def directional_target(
    error: torch.Tensor,
    setpoint: torch.Tensor,
    ee: torch.Tensor,
    nominal: torch.Tensor,
    alpha: torch.Tensor,
    beta: torch.Tensor,
    gain: torch.Tensor,
    max_delta: torch.Tensor,
    lead: int,
    beta_min: float = 1e-3,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The directional targets ``a* [T, 6]`` of one episode and their weights ``beta [T]`` (module doc).

    Args:
        error: the pose error to the reference before each step and after the last ``[T + 1, 6]``
            (:func:`pose_error`).
        setpoint: the pose the env received at each step ``[T, 7]`` (``("next", "env_action")``).
        ee: the end-effector pose at each step ``[T, 7]`` (the composition's current pose).
        nominal: the nominal pose the composition used ``[T, 7]``.
        alpha, beta: the gate's adaptation parameters ``[T, 1]``.
        gain: ``G`` per axis ``[6]`` (set-point change per unit of error: position, rotation vector).
        max_delta: the residual range per axis ``[6]`` (metres, radians).
        lead: ``d >= 0``; errors past the episode's end are read at its last pose.
        beta_min: steps with ``beta <= beta_min`` get weight 0 (the residual does not reach the env).

    Returns:
        ``(target [T, 6], weight [T])``; targets are clipped to ``[-1, 1]``.

    Examples:
        >>> T, pose = 2, torch.tensor([0.0, 0, 0.1, 1, 0, 0, 0])
        >>> error = torch.tensor([[0.002, 0, 0, 0, 0, 0]]).expand(T + 1, 6)  # 2 mm short in x
        >>> target, weight = directional_target(error, pose.expand(T, 7), pose.expand(T, 7),
        ...     pose.expand(T, 7), torch.ones(T, 1), torch.ones(T, 1), torch.full((6,), 2.0),
        ...     torch.tensor([0.01] * 3 + [0.1] * 3), lead=1)
        >>> [round(v, 3) for v in target[0].tolist()], weight.tolist()  # 2 x 2 mm in x: 0.4 of the 1 cm
        ([0.4, 0.0, 0.0, 0.0, 0.0, 0.0], [1.0, 1.0])
    """
    T = setpoint.shape[0]
    later = (torch.arange(T) + lead).clamp(max=error.shape[0] - 1)  # [T]
    correction = gain * error[later]  # [T, 6]
    s_p = setpoint[:, :3] + correction[:, :3]  # [T, 3]
    s_q = quat_multiply(axis_angle_to_quat(correction[:, 3:]), quat_normalize(setpoint[:, 3:]))  # [T, 4]
    base_p = ee[:, :3] + alpha * (nominal[:, :3] - ee[:, :3])  # [T, 3]
    base_q = quat_slerp(quat_normalize(ee[:, 3:]), quat_normalize(nominal[:, 3:]), alpha)  # [T, 4]
    b = beta.clamp(min=beta_min)  # [T, 1]
    delta = torch.cat([(s_p - base_p) / b, quat_difference(s_q, base_q) / b], -1)  # [T, 6]
    weight = torch.where(beta.reshape(-1) > beta_min, beta.reshape(-1), torch.zeros(()))  # [T]
    return (delta / max_delta).clamp(-1.0, 1.0), weight


class DirectionalTargets:
    """The directional targets of the last ``cfg.keep_episodes`` episodes, built from collected batches.

    :meth:`add` takes the collector's batches ``[T]`` (one env) as they come; steps of an unfinished episode
    wait until it ends. Each finished episode contributes its gated steps as ``observation``, ``target``
    and ``weight``; the kept episodes' targets fill a ``TensorDictReplayBuffer`` that :meth:`sample` draws
    uniform batches from. With ``cfg.interest_offset = "from_reward"`` the interest object's unobserved
    offset is refit to the rewards of the kept episodes after each finished one
    (:func:`~torchrl_residual.training.offset.fit_interest_offset`) and every kept episode's targets are
    recomputed with it. The state (for checkpoints) holds the finished episodes only: a resumed run starts
    a new episode.

    Args:
        cfg: the target's reference, lead, gains, memory and offset estimate.
        max_delta: the residual range per axis ``[6]``.
        goal: the interest object's goal pose in T ``[7]`` (``reference="interest_goal"``).
        ee_goal: the end-effector's goal pose ``[7]`` (``reference="ee_goal"``).
        reward_model: the env's reward of true interest poses ``[N, 7] -> [N]`` (its ``interest_reward``),
            needed by ``interest_offset="from_reward"``.
    """

    def __init__(
        self, cfg: TargetConfig, max_delta: torch.Tensor, goal: torch.Tensor, ee_goal: torch.Tensor,
        reward_model=None,
    ):  # fmt: skip
        self.cfg, self.max_delta, self.goal, self.ee_goal = cfg, max_delta, goal, ee_goal
        self.gain = cfg.gain / torch.tensor(cfg.response)  # [6], G = L J_d^-1
        self.estimate_offset = cfg.interest_offset == "from_reward"
        if self.estimate_offset and reward_model is None:
            raise ValueError(
                "agent.target.interest_offset: 'from_reward' needs the env's reward of the interest pose "
                "(an interest_reward method, as UbongoEnv and PoseLagEnv have); use 'none'"
            )
        self.reward_model = reward_model
        self.offset = torch.zeros(6)  # (delta_p, delta_nu): the true interest pose is interest_pose o offset
        self.offset_rms = float("nan")  # the reward residual of the last fit
        self.episodes: collections.deque[TensorDictBase] = collections.deque(maxlen=cfg.keep_episodes)
        self.raw: collections.deque[TensorDictBase] = collections.deque(maxlen=cfg.keep_episodes)
        self.open: TensorDictBase | None = None  # the steps of the episode still running
        self.replay: TensorDictReplayBuffer | None = None  # the kept episodes' targets, refilled per episode

    def episode_error(self, episode: TensorDictBase) -> torch.Tensor:
        """The pose error to the configured reference ``[T + 1, 6]`` of one finished episode ``[T]``."""

        def poses(key):  # [T + 1, 7]: before each step, and after the last
            return torch.cat([episode[key], episode["next", key][-1:]])

        if self.cfg.reference == "interest_goal":
            interest = poses("interest_pose")
            if self.estimate_offset:  # the estimated true pose of the interest object
                offset = offset_pose(self.offset).to(interest.dtype)
                interest = pose_compose(interest, offset.expand_as(interest))
            error = pose_error(self.goal.expand_as(interest), interest)
        elif self.cfg.reference == "ee_goal":
            ee = poses("ee_pose")
            error = pose_error(self.ee_goal.expand_as(ee), ee)
        else:
            error = pose_error(poses("nominal_pose"), poses("ee_pose"))
        return error

    def episode_targets(self, episode: TensorDictBase) -> TensorDictBase:
        """``observation``, ``target`` and ``weight`` of the gated steps of one finished episode ``[T]``."""
        target, weight = directional_target(
            self.episode_error(episode),
            episode["next", "env_action"],
            episode["ee_pose"],
            episode["nominal_pose"],
            episode["alpha"],
            episode["beta"],
            self.gain,
            self.max_delta,
            self.cfg.lead,
        )
        gated = weight > 0
        return TensorDict(
            {"observation": episode["observation"][gated], "target": target[gated], "weight": weight[gated]},
            batch_size=[int(gated.sum())],
        )

    def fit_offset(self) -> None:
        """Refit the offset to the rewards of the kept episodes, then recompute their targets."""
        steps = torch.cat(list(self.raw))
        stable = ~steps.get(("next", "unstable"), torch.zeros(steps.shape[0], 1, dtype=torch.bool))
        stable = stable.reshape(-1)  # [N]: an unstable step's reward is not the pose's
        observed = steps["next", "interest_pose"][stable]  # [N, 7]
        reward = steps["next", "reward"].reshape(-1)[stable]  # [N]
        offset, self.offset_rms = fit_interest_offset(observed, reward, self.reward_model, self.offset)
        self.offset = offset.float()
        self.episodes = collections.deque(
            (self.episode_targets(e) for e in self.raw), maxlen=self.cfg.keep_episodes
        )

    def add(self, data: TensorDictBase) -> int:
        """Split ``data [T]`` at its episode ends, store each finished episode's targets; returns how many."""
        selected = data.select(*_EPISODE_KEYS)
        if self.estimate_offset:  # strict=False: the toy env has no unstable flag
            selected.update(data.select(*_REWARD_KEYS, strict=False))
        steps = selected if self.open is None else torch.cat([self.open, selected])
        ends = steps["next", "done"].reshape(-1).nonzero().reshape(-1).tolist()
        start = 0
        for end in ends:
            episode = steps[start : end + 1]
            if self.estimate_offset:  # its targets come with the refit below
                self.raw.append(episode)
            else:
                self.episodes.append(self.episode_targets(episode))
            start = end + 1
        self.open = steps[start:] if start < steps.shape[0] else None
        if ends:
            if self.estimate_offset:
                self.fit_offset()
            self._refill()
        return len(ends)

    def _refill(self) -> None:
        """The replay holds exactly the kept episodes' targets (they change with each offset refit)."""
        self.replay = TensorDictReplayBuffer(storage=TensorStorage(torch.cat(list(self.episodes))))  # [N]

    def sample(self, batch_size: int) -> TensorDictBase:
        """A uniform batch ``[batch_size]`` of stored targets (TorchRL's ``RandomSampler``: torch's global
        generator, one ``randint`` per call)."""
        return self.replay.sample(batch_size)

    def metrics(self) -> dict[str, float]:
        """The offset estimate (millimetres, degrees) and its fit's reward residual, when estimated."""
        if not self.estimate_offset:
            return {}
        p, nu = self.offset[:3] * 1000.0, self.offset[3:] * (180.0 / torch.pi)
        out = {f"offset_{axis}_mm": float(v) for axis, v in zip("xyz", p)}
        out.update({f"offset_r{axis}_deg": float(v) for axis, v in zip("xyz", nu)})
        out["offset_fit_rms"] = self.offset_rms
        return out

    def __len__(self) -> int:
        return 0 if self.replay is None else len(self.replay)

    def state_dict(self) -> dict:
        """The kept episodes as nested dicts of tensors (weights-only loadable) and the offset ``[6]``."""
        return {
            "episodes": [tensordict_to_plain(td) for td in self.episodes],
            "raw": [tensordict_to_plain(td) for td in self.raw],
            "offset": self.offset.clone(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`'s output (episodes as plain dicts, or as TensorDicts)."""

        def restored(items):
            return [p if isinstance(p, TensorDictBase) else tensordict_from_plain(p) for p in items]

        self.episodes = collections.deque(restored(state["episodes"]), maxlen=self.cfg.keep_episodes)
        self.raw = collections.deque(restored(state.get("raw", [])), maxlen=self.cfg.keep_episodes)
        self.offset = state.get("offset", torch.zeros(6)).float()
        self.open = None
        self.replay = None
        if self.episodes:
            self._refill()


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
