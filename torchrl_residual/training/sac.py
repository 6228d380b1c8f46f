"""SAC on the residual (paper Sec. III-C, III-E and IV-A): actor, twin critics, ``SACLoss``, the learner.

The residual policy :math:`\\pi_\\theta(a|s)` is a squashed Gaussian over the 6-D residual
``[delta p, delta r]`` (position and axis-angle, Sec. III-E): one MLP with two hidden layers of
128 ReLU units computes ``2 * A`` outputs, split by :class:`~tensordict.nn.NormalParamExtractor` into
the mean and the standard deviation, so both share their features up to the last linear layer, and a
``TanhNormal`` squashes the sample to the residual bounds. The last layer starts with small weights
and a zero bias, so the initial residual mean is close to 0 (Sec. IV-B: "we initialize the policy
neural network to output means close to 0, as is common in RRL").

The Q-functions are the same two-layer 128-unit ReLU MLPs over ``[observation, action]``; TorchRL's
:class:`~torchrl.objectives.SACLoss` duplicates one into two Q networks with target copies, learns the
entropy weight alpha, and uses the TD(0) target with ``gamma = 0.99``. Actor, critics and alpha are
optimised by one Adam at ``3e-4`` (Adam's step is per parameter, so this is the same as three Adams).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import NormalParamExtractor
from torch import nn
from torchrl.data import Bounded, Composite, TensorSpec
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import SACLoss, SoftUpdate

from .config import SACConfig, SACDirectionalConfig
from .modules import TensorModule
from .replay import make_replay_buffer, prepare_for_replay
from .targets import DirectionalTargets

__all__ = ["make_sac_modules", "make_loss", "ForeachSoftUpdate", "SACLearner", "SACDirectionalLearner"]

#: Lower bound of the policy's standard deviation (before the tanh).
SCALE_LB = 1e-4


def _action_leaf(action_spec: TensorSpec) -> Bounded:
    if isinstance(action_spec, Composite):
        action_spec = action_spec["action"]
    if not isinstance(action_spec, Bounded) or len(action_spec.shape) != 1:
        raise ValueError(
            f"action_spec: expected an unbatched Bounded [A] spec (the residual box), got {action_spec}; "
            "pass env.full_action_spec_unbatched['action']"
        )
    return action_spec


def make_sac_modules(
    cfg: SACConfig, obs_dim: int, action_spec: TensorSpec, obs_key: str = "observation"
) -> tuple[ProbabilisticActor, TensorModule]:
    """The residual actor and one Q network (paper Sec. IV-A: ``cfg.hidden`` ReLU layers for both).

    Args:
        cfg: the SAC config (``hidden``, ``init_scale``, ``init_weight``).
        obs_dim: the width ``D`` of the policy observation ``[*B, D]``.
        action_spec: the residual action spec, ``Bounded`` of shape ``[A]`` (the policy side, ``[-1, 1]^6``).
        obs_key: the observation key read by actor and critic.

    Returns:
        ``(actor, qvalue)``: a :class:`ProbabilisticActor` writing ``action`` (and ``loc``/``scale``), and a
        :class:`~torchrl_residual.training.modules.TensorModule` reading ``(obs_key, "action")`` and writing
        ``state_action_value`` (TorchRL's ``ValueOperator`` keys).

    Examples:
        >>> from torchrl.data import Bounded
        >>> actor, qvalue = make_sac_modules(SACConfig(), 8, Bounded(-1.0, 1.0, shape=(6,)))
        >>> actor.module[0].module[0][-1].out_features  # mean and std of the 6-D residual
        12
    """
    spec = _action_leaf(action_spec)
    act_dim = spec.shape[-1]
    actor_mlp = MLP(
        in_features=obs_dim, out_features=2 * act_dim, num_cells=cfg.hidden, activation_class=nn.ReLU
    )
    last = actor_mlp[-1]
    with torch.no_grad():
        last.weight.uniform_(-cfg.init_weight, cfg.init_weight)
        last.bias.zero_()  # zero loc bias: mean ~ 0; zero scale bias: std = init_scale
    actor_net = nn.Sequential(
        actor_mlp, NormalParamExtractor(scale_mapping=f"biased_softplus_{cfg.init_scale}", scale_lb=SCALE_LB)
    )
    actor = ProbabilisticActor(
        TensorModule(actor_net, in_keys=[obs_key], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high, "tanh_loc": False},
        return_log_prob=False,
    )
    qvalue = TensorModule(
        MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=cfg.hidden, activation_class=nn.ReLU),
        in_keys=[obs_key, "action"],
        out_keys=["state_action_value"],
    )
    return actor, qvalue


class ForeachSoftUpdate(SoftUpdate):
    """TorchRL's :class:`~torchrl.objectives.SoftUpdate` (Polyak averaging, ``target <- lerp(target,
    source, tau)``) as one multi-tensor ``torch._foreach_lerp_`` over every target parameter: the same values,
    bit for bit (``tests/test_modules.py``), without the per-module TensorDict ``lerp_``
    (``benchmarks/sac_update.py``: 0.04 against 0.15 ms a step on one CPU thread)."""

    def step(self) -> None:
        if not self.initialized:
            raise RuntimeError(f"{type(self).__name__} must be initialized (init_()) before calling step()")
        for name in self._target_names:  # as SoftUpdate.step: the loss module's target properties
            getattr(self.loss_module, name)
        sources, targets = [], []
        for key, source in self._sources.items():
            target = self._targets.get(f"target_{key}")
            for leaf in source.keys(True, True):
                value = target.get(leaf)
                if value.requires_grad:  # as SoftUpdate: a target is never trained
                    raise RuntimeError("the target parameter is part of a graph.")
                sources.append(source.get(leaf).data)
                targets.append(value.data)
        torch._foreach_lerp_(targets, sources, 1 - self.eps)


def make_loss(cfg: SACConfig, actor: ProbabilisticActor, qvalue: TensorModule) -> tuple[SACLoss, SoftUpdate]:
    """SAC v2 loss with two Q networks and a learned entropy weight, and its Polyak target update.

    ``cfg.target_entropy`` ``"auto"`` is TorchRL's ``-A`` (``-6`` for the 6-D residual); ``cfg.gamma`` goes
    to the TD(0) value estimator (Sec. IV-A: ``gamma = 0.99``).
    """
    loss = SACLoss(
        actor_network=actor,
        qvalue_network=qvalue,
        num_qvalue_nets=2,
        loss_function="l2",
        alpha_init=cfg.alpha_init,
        fixed_alpha=cfg.fixed_alpha,
        target_entropy=cfg.target_entropy if cfg.target_entropy == "auto" else float(cfg.target_entropy),
        delay_qvalue=True,
    )
    loss.make_value_estimator(gamma=cfg.gamma)
    return loss, ForeachSoftUpdate(loss, tau=cfg.tau)


class SACLearner:
    """The paper's learner: SAC updates from a replay buffer of the collected residual transitions.

    ``learn`` stores each collected batch (the agent's residual under ``action``, never the composed pose;
    :func:`~torchrl_residual.training.replay.prepare_for_replay`) and, once ``cfg.init_random_frames`` frames
    are collected, makes ``cfg.updates_per_frame`` SAC updates per new frame: losses, one backward of their
    sum (they depend on disjoint parameters), one Adam step, the Polyak update of the target critics.

    ``cfg.compile`` runs the loss's forward through ``torch.compile`` and steps the fused Adam
    (``benchmarks/sac_update.py``: on one CPU thread an update in 2.27 ms against 3.47 eager, 1.20 times the
    plain PyTorch update, on the VM's current host; compiling takes 12-53 s at the first updates). The
    losses are eager PyTorch's to float rounding with TorchInductor's ``fallback_random``
    (``tests/test_sac_compile.py``); without it the compiled graph draws its own random numbers, so a
    compiled run is another draw of the same seed.

    Args:
        cfg: the SAC config.
        obs_dim: the width of the agent's ``observation``.
        action_spec: the residual action spec (``env.full_action_spec_unbatched["action"]``).
        device: where the networks, the loss, the replay storage and the updates live (the collected
            batches arrive on the CPU and are moved here once, in ``learn``).

    Examples:
        >>> from torchrl.data import Bounded
        >>> learner = SACLearner(SACConfig(), 8, Bounded(-1.0, 1.0, shape=(6,)))
        >>> learner.init_random_frames, len(learner.replay)
        (100, 0)
    """

    def __init__(
        self, cfg: SACConfig, obs_dim: int, action_spec: TensorSpec, device: torch.device | str = "cpu"
    ):
        self.cfg, self.device = cfg, torch.device(device)
        self.action_spec = _action_leaf(action_spec).to(self.device)
        self.actor, self.qvalue = make_sac_modules(cfg, obs_dim, self.action_spec)
        self.actor.to(self.device)
        self.qvalue.to(self.device)
        # the collector samples the squashed Gaussian; the evaluation takes tanh(loc) (DETERMINISTIC)
        self.policy = self.eval_policy = self.actor
        self.init_random_frames = cfg.init_random_frames
        self.loss, self.target_updater = make_loss(cfg, self.actor, self.qvalue)
        self.loss.to(self.device)  # log alpha and the target entropy; the networks are there already
        # the same loss module, its forward compiled by TorchInductor (the parameters are the module's); the
        # compiled graph takes and returns plain dicts of tensors, whose guards cost less than a TensorDict's,
        # and calls its kernels from C++ (cpp_wrapper) instead of a generated Python function
        self._compiled_losses = (
            torch.compile(self._losses, options={"cpp_wrapper": True}) if cfg.compile else None
        )
        # foreach: the multi-tensor Adam, the same update (bit for bit) with less per-step overhead on the
        # CPU; compiled, the fused Adam (one kernel; a compiled run is another draw of the seed already)
        fast = {"fused": True} if cfg.compile else {"foreach": True}
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=cfg.lr, **fast)
        self.replay = make_replay_buffer(cfg.batch_size, cfg.buffer_size, device=self.device)
        self.updates = 0

    def actor_loss_extra(self) -> torch.Tensor | None:
        """A term added to the actor's loss (none for the paper's SAC)."""
        return None

    def _losses(self, transitions: dict) -> dict[str, torch.Tensor]:
        """``SACLoss``'s output for a replay batch given as a nested dict of tensors (the compiled path)."""
        batch = TensorDict(transitions, batch_size=transitions["observation"].shape[:1])
        return dict(self.loss(batch).items())

    def update(self, batch: TensorDictBase) -> TensorDictBase:
        """One SAC update on a replay batch; returns the detached losses, ``alpha`` and ``entropy``."""
        if self._compiled_losses is None:
            out = self.loss(batch)
        else:
            out = TensorDict(self._compiled_losses(batch.to_dict()), batch_size=[])
        total = out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]
        extra = self.actor_loss_extra()
        if extra is not None:
            total = total + extra
            out.set("loss_directional", extra)
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        self.optimizer.step()
        self.target_updater.step()
        self.updates += 1
        return out.detach()

    def learn(self, data: TensorDictBase, frames: int) -> dict[str, float]:
        """Store the collected batch ``data [T]`` and update; ``frames`` counts every frame so far."""
        self.replay.extend(prepare_for_replay(data, self.action_spec.shape[-1]).to(self.device))
        new = frames - max(frames - data.numel(), self.cfg.init_random_frames)  # frames after the random ones
        if new <= 0 or len(self.replay) < self.cfg.batch_size:
            return {}
        for _ in range(max(1, round(new * self.cfg.updates_per_frame))):
            out = self.update(self.replay.sample().to(self.device))  # a restored replay may sit on the CPU
        metrics = {k: float(v) for k, v in out.items() if v.ndim == 0}
        return {**metrics, "updates": float(self.updates)}

    def state_dict(self, keep_replay: bool = True) -> dict:
        """Loss module (actor, critics, target critics, log alpha), Adam state, replay, update count."""
        return {
            "loss": self.loss.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "replay": self.replay.state_dict() if keep_replay else None,
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        if state.get("replay") is not None:
            self.replay.load_state_dict(state["replay"])
        self.updates = state["updates"]


class SACDirectionalLearner(SACLearner):
    r"""The paper's SAC with the directional target in the actor's loss (in the spirit of TD3+BC):

    .. math::
        \mathcal L_\pi = \mathcal L_\pi^{SAC} + \lambda\, \mathbb E_{s \sim \mathcal D^*}
        \lVert \tanh(\mu(s)) - a^*(s) \rVert^2,

    with :math:`a^*` the directional targets of the last episodes
    (:class:`~torchrl_residual.training.directional.DirectionalTargets`) and :math:`\mu` the actor's mean.
    The term supplies the action gradient the critic cannot; SAC's losses and replay are unchanged.

    Args:
        cfg: SAC's config plus ``weight`` (lambda) and the ``target``.
        obs_dim, action_spec, device: as :class:`SACLearner`.
        max_delta: the residual range per axis ``[6]``.
        goal, ee_goal: the interest object's and the end-effector's goal poses ``[7]``.
        reward_model: the env's reward of true interest poses (``DirectionalTargets``).
    """

    def __init__(self, cfg: SACDirectionalConfig, obs_dim: int, action_spec: TensorSpec,
                 max_delta: torch.Tensor, goal: torch.Tensor, ee_goal: torch.Tensor,
                 device: torch.device | str = "cpu", reward_model=None):  # fmt: skip
        super().__init__(cfg, obs_dim, action_spec, device)
        self.targets = DirectionalTargets(cfg.target, max_delta, goal, ee_goal, reward_model)

    def actor_loss_extra(self) -> torch.Tensor | None:
        if len(self.targets) == 0 or self.cfg.weight == 0:
            return None
        batch = self.targets.sample(self.cfg.batch_size).to(self.device)
        loc = self.actor.module[0](batch.select("observation"))["loc"]  # [N, 6], the actor's mean
        return self.cfg.weight * (torch.tanh(loc) - batch["target"]).pow(2).sum(-1).mean()

    def learn(self, data: TensorDictBase, frames: int) -> dict[str, float]:
        self.targets.add(data)
        metrics = super().learn(data, frames)
        return {**metrics, **self.targets.metrics()} if metrics else metrics

    def state_dict(self, keep_replay: bool = True) -> dict:
        state = super().state_dict(keep_replay)
        state["targets"] = self.targets.state_dict() if keep_replay else None
        return state

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        if state.get("targets") is not None:
            self.targets.load_state_dict(state["targets"])
