"""SAC agent for the residual policy (paper Sec. III-E and IV-A): actor, twin critics, loss, one update.

The residual policy :math:`\\pi_\\theta(a|s)` is a squashed Gaussian over the 6-D residual
``[delta p, delta r]`` (position and axis-angle, Sec. III-E): one MLP with two hidden layers of
128 ReLU units computes ``2 * A`` outputs, split by :class:`~tensordict.nn.NormalParamExtractor` into
the mean and the standard deviation, so both share their features up to the last linear layer, and a
``TanhNormal`` squashes the sample to the residual bounds. The last layer starts with small weights
and a zero bias, so the initial residual mean is close to 0 (Sec. IV-B: "we initialize the policy
neural network to output means close to 0, as is common in RRL").

The Q-functions are the same two-layer 128-unit ReLU MLPs over ``[observation, action]``; TorchRL's
:class:`~torchrl.objectives.SACLoss` duplicates one into two Q networks with target copies, learns the
entropy weight alpha, and uses the TD(0) target with ``gamma = 0.99``. All parameters are optimised
with Adam at ``3e-4`` (Sec. IV-A); actor, critics and alpha are three parameter groups of one Adam,
the same update as three Adams with one step call.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import Bounded, Composite, TensorSpec
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import REDQLoss, SACLoss, SoftUpdate

__all__ = [
    "SACAgent",
    "DuelingQ",
    "ForeachSoftUpdate",
    "make_sac_agent",
    "make_loss",
    "make_optimizer",
    "update",
]


class _DirectWriteModule(TensorDictModule):
    """A :class:`TensorDictModule` that writes plain-tensor outputs with ``set`` directly.

    tensordict 0.14's ``_write_to_tensordict`` passes every output through ``TensorDict.from_any``, which
    for a plain tensor ends in ``importlib.util.find_spec("pandas")``: a file-system search on every
    forward (about 0.15 ms each, 7 per SAC update, ~1 ms of a ~7 ms update on this machine; see
    ``benchmarks/sac_update.py``). Outputs that are not plain tensors take the library path.
    """

    def _write_to_tensordict(self, tensordict, tensors, tensordict_out=None, out_keys=None):
        if (
            tensordict_out is not None
            or self.inplace is not True
            or not all(type(t) is torch.Tensor or isinstance(t, nn.Parameter) for t in tensors)
        ):
            return super()._write_to_tensordict(tensordict, tensors, tensordict_out, out_keys)
        out_keys = self.out_keys_source if out_keys is None else out_keys
        if len(tensors) != len(out_keys):
            raise RuntimeError(f"{len(tensors)} tensors for out_keys {out_keys}")
        for key, tensor in zip(out_keys, tensors):
            if key != "_":
                tensordict.set(key, tensor)
        return tensordict


class _DirectWriteValueOperator(_DirectWriteModule, ValueOperator):
    """:class:`ValueOperator` with the direct write of :class:`_DirectWriteModule`."""


class ForeachSoftUpdate(SoftUpdate):
    """:class:`~torchrl.objectives.SoftUpdate` whose step is one ``torch._foreach_lerp_`` over all leaves.

    The same Polyak average, ``target <- (1 - tau) * target + tau * source``, as the library's per-leaf
    TensorDict ``lerp_`` (0.9 ms per step here), in about 0.1 ms. The leaf lists are taken once after
    :meth:`init_`; parameters are updated in place by the optimiser and by ``load_state_dict``, so they stay
    valid.
    """

    def _leaf_lists(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        cached = self.__dict__.get("_foreach_leaves")
        if cached is None:
            sources, targets = [], []
            for key, source in self._sources.items(True, True):
                key = key if isinstance(key, tuple) else (key,)
                sources.append(source.data)
                targets.append(self._targets.get(("target_" + key[0], *key[1:])).data)
            cached = self.__dict__["_foreach_leaves"] = (sources, targets)
        return cached

    def step(self) -> None:
        if not self.initialized:
            return super().step()  # raises the library's message
        sources, targets = self._leaf_lists()
        torch._foreach_lerp_(targets, sources, 1.0 - self.eps)


class DuelingQ(nn.Module):
    """``Q(s, a) = V(s) + A(s, a) - A(s, 0)``: the action-dependent part has its own network, 0 at ``a = 0``.

    With a plain MLP over ``[s, a]`` the critic's fitting error in the state direction (Q varies by
    hundreds across states) leaks into ``dQ/da``, which is all the actor reads; here ``V`` carries the state
    dependence and the actor's gradient comes from ``A`` alone. Both are MLPs with the given hidden widths.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int]):
        super().__init__()
        cells = list(hidden)
        self.value = MLP(in_features=obs_dim, out_features=1, num_cells=cells, activation_class=nn.ReLU)
        self.advantage = MLP(
            in_features=obs_dim + act_dim, out_features=1, num_cells=cells, activation_class=nn.ReLU
        )

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        zero = torch.zeros_like(action)
        advantage = self.advantage(torch.cat([observation, action], -1))
        return self.value(observation) + advantage - self.advantage(torch.cat([observation, zero], -1))


def _obs_dim(observation: int | TensorSpec | Composite, obs_key: str) -> int:
    """Width of the policy observation from an int, a leaf spec or a Composite holding ``obs_key``."""
    if isinstance(observation, Composite):
        if obs_key not in observation.keys(True):
            raise ValueError(f"observation spec: no key {obs_key!r} (keys: {list(observation.keys(True))})")
        observation = observation[obs_key]
    if isinstance(observation, TensorSpec):
        if len(observation.shape) < 1:
            raise ValueError(
                f"observation spec: expected a [*, D] spec, got shape {tuple(observation.shape)}"
            )
        return int(observation.shape[-1])
    if isinstance(observation, bool) or not isinstance(observation, int) or observation < 1:
        raise ValueError(f"observation: expected a positive int or a spec, got {observation!r}")
    return observation


def _action_leaf(action_spec: TensorSpec) -> Bounded:
    if isinstance(action_spec, Composite):
        if "action" not in action_spec.keys():
            raise ValueError("action_spec: a Composite must hold an 'action' leaf")
        action_spec = action_spec["action"]
    if not isinstance(action_spec, Bounded):
        raise ValueError(
            f"action_spec: expected a Bounded spec (the residual box), got {type(action_spec).__name__}"
        )
    if len(action_spec.shape) != 1:
        raise ValueError(
            f"action_spec: expected an unbatched [A] spec, got shape {tuple(action_spec.shape)};"
            " pass env.full_action_spec_unbatched['action']"
        )
    return action_spec


def make_sac_agent(
    observation: int | TensorSpec | Composite,
    action_spec: TensorSpec,
    hidden: Sequence[int] = (128, 128),
    *,
    obs_key: str = "observation",
    init_scale: float = 1.0,
    scale_lb: float = 1e-4,
    init_weight: float = 1e-3,
    critic_layer_norm: bool = False,
    critic: str = "mlp",
    critic_extra: tuple[str, int] | None = None,
    actor_hidden: Sequence[int] | None = None,
) -> tuple[ProbabilisticActor, ValueOperator]:
    """Build the residual actor and one Q network (paper Sec. IV-A: two layers of 128 ReLU units).

    Args:
        observation: the policy observation width ``D``, or its spec (a leaf ``[D]`` or a Composite holding
            ``obs_key``).
        action_spec: the residual action spec, ``Bounded`` of shape ``[A]`` (the policy side, ``[-1, 1]^6``).
        hidden: hidden layer widths, shared by actor and critic.

    Keyword Args:
        obs_key: the observation key read by actor and critic.
        init_scale: the initial standard deviation (before the tanh) for a zero input of the last layer.
        scale_lb: the lower bound of the standard deviation.
        init_weight: the last actor layer's weights are drawn from ``U(-init_weight, init_weight)`` and its
            bias is zero, so the initial residual mean is within about ``init_weight * ||h||_1`` of 0.
        critic: ``"mlp"`` (the paper's MLP over ``[s, a]``) or ``"dueling"`` (:class:`DuelingQ`).
        critic_extra: ``(key, width)`` of an input only the critic reads (an asymmetric critic, Pinto et al.
            2018: e.g. the simulator's ``privileged_state``); the actor keeps the paper's observation.
        critic_layer_norm: a ``LayerNorm`` after each hidden linear layer of the Q network (Ball et al. 2023,
            RLPD): it bounds how far the critic extrapolates to actions the replay has not seen, the
            failure in which the actor drives the residual to a corner of its box.
        actor_hidden: the actor's own hidden widths (``None``: ``hidden``, the paper's). ``[]`` makes the
            actor linear in the observation before the tanh: mean and pre-softplus std are affine maps, so
            the deterministic residual is a saturated proportional law plus a bias (the form of
            :func:`~torchrl_residual.training.scripted.feedback_residual`), which cannot vary from state to
            state the way a 128-unit MLP fitted to a noisy critic can.

    Returns:
        ``(actor, qvalue)``: a :class:`ProbabilisticActor` writing ``action`` (and ``loc``/``scale``), and a
        :class:`ValueOperator` reading ``(obs_key, "action")`` and writing ``state_action_value``.
    """
    obs_dim = _obs_dim(observation, obs_key)
    spec = _action_leaf(action_spec)
    hidden = [int(h) for h in hidden]
    if not hidden or min(hidden) < 1:
        raise ValueError(f"hidden: expected positive layer widths, got {hidden}")
    actor_hidden = hidden if actor_hidden is None else [int(h) for h in actor_hidden]
    if actor_hidden and min(actor_hidden) < 1:
        raise ValueError(f"actor_hidden: expected positive layer widths (or none), got {actor_hidden}")
    if not init_scale > scale_lb > 0:
        raise ValueError(f"init_scale/scale_lb: need init_scale > scale_lb > 0, got {init_scale}, {scale_lb}")
    if not init_weight >= 0:
        raise ValueError(f"init_weight: expected >= 0, got {init_weight}")
    act_dim = spec.shape[-1]

    actor_mlp = MLP(
        in_features=obs_dim, out_features=2 * act_dim, num_cells=actor_hidden, activation_class=nn.ReLU
    )
    last = actor_mlp[-1]
    with torch.no_grad():
        last.weight.uniform_(-init_weight, init_weight)
        last.bias.zero_()  # zero loc bias: mean ~ 0; zero scale bias: std = init_scale
    actor_net = nn.Sequential(
        actor_mlp, NormalParamExtractor(scale_mapping=f"biased_softplus_{init_scale}", scale_lb=scale_lb)
    )
    actor = ProbabilisticActor(
        _DirectWriteModule(actor_net, in_keys=[obs_key], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high, "tanh_loc": False},
        return_log_prob=False,
    )
    extra_keys, extra_dim = ([critic_extra[0]], int(critic_extra[1])) if critic_extra else ([], 0)
    if critic not in ("mlp", "dueling"):
        raise ValueError(f"critic: expected 'mlp' or 'dueling', got {critic!r}")
    if critic == "dueling":
        if extra_keys:
            raise ValueError("critic_extra: only for the 'mlp' critic")
        if critic_layer_norm:
            raise ValueError("critic_layer_norm: only for the 'mlp' critic")
        dueling = DuelingQ(obs_dim, act_dim, hidden)
        return actor, _DirectWriteValueOperator(dueling, in_keys=[obs_key, "action"])
    norm = {}
    if critic_layer_norm:
        norm = {"norm_class": nn.LayerNorm, "norm_kwargs": [{"normalized_shape": h} for h in hidden]}
    qvalue = _DirectWriteValueOperator(
        MLP(
            in_features=obs_dim + extra_dim + act_dim,
            out_features=1,
            num_cells=hidden,
            activation_class=nn.ReLU,
            **norm,
        ),
        in_keys=[obs_key, *extra_keys, "action"],
    )
    return actor, qvalue


def make_loss(
    actor: ProbabilisticActor,
    qvalue: ValueOperator,
    *,
    gamma: float = 0.99,
    tau: float = 0.005,
    alpha_init: float = 1.0,
    loss_function: str = "l2",
    target_entropy: float | str = "auto",
    deactivate_vmap: bool = False,
    ensemble: str = "sac",
    num_qvalue_nets: int = 2,
    sub_sample_len: int = 2,
) -> tuple[SACLoss | REDQLoss, ForeachSoftUpdate]:
    """SAC v2 loss with two Q networks and a learned entropy weight, and its Polyak target update.

    ``target_entropy``: ``"auto"`` is TorchRL's ``-A`` (``-6`` for the 6-D residual); a number sets it (lower
    means a less random policy at the same return). ``gamma`` goes to the TD(0) value estimator
    (Sec. IV-A: ``gamma = 0.99``).

    ``ensemble="redq"`` takes TorchRL's :class:`~torchrl.objectives.REDQLoss` instead (Chen et al. 2021):
    ``num_qvalue_nets`` critics, the TD target from the minimum over ``sub_sample_len`` of them drawn at each
    update, and the actor's gradient from the *mean* over all of them, which averages out the critics'
    independent errors in the action gradient (SAC's actor follows the minimum of its two). The entropy
    weight is learned as in SAC (REDQLoss's default clamp to [0.1, 10] is widened to [1e-8, 1e8]).
    ``ensemble="sac"`` with ``num_qvalue_nets > 2`` is SAC's clipped double Q over more critics.
    """
    if ensemble not in ("sac", "redq"):
        raise ValueError(f"ensemble: expected 'sac' or 'redq', got {ensemble!r}")
    if isinstance(num_qvalue_nets, bool) or not isinstance(num_qvalue_nets, int) or num_qvalue_nets < 2:
        raise ValueError(f"num_qvalue_nets: expected an integer >= 2, got {num_qvalue_nets!r}")
    if ensemble == "redq" and not (
        isinstance(sub_sample_len, int)
        and not isinstance(sub_sample_len, bool)
        and 1 <= sub_sample_len < num_qvalue_nets
    ):
        raise ValueError(
            f"sub_sample_len: expected an integer in [1, num_qvalue_nets={num_qvalue_nets}), "
            f"got {sub_sample_len!r}"
        )
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma: expected 0 <= gamma < 1 (paper Sec. III-C), got {gamma}")
    if not 0.0 < tau <= 1.0:
        raise ValueError(f"tau: expected 0 < tau <= 1, got {tau}")
    if not alpha_init > 0:
        raise ValueError(f"alpha_init: expected > 0, got {alpha_init}")
    if target_entropy != "auto" and (
        isinstance(target_entropy, (bool, str)) or not math.isfinite(float(target_entropy))
    ):
        raise ValueError(f"target_entropy: expected 'auto' or a finite number, got {target_entropy!r}")
    common = {
        "actor_network": actor,
        "qvalue_network": qvalue,
        "num_qvalue_nets": num_qvalue_nets,
        "loss_function": loss_function,
        "alpha_init": alpha_init,
        "fixed_alpha": False,
        "target_entropy": target_entropy if target_entropy == "auto" else float(target_entropy),
        "delay_qvalue": True,
        "deactivate_vmap": deactivate_vmap,
    }
    if ensemble == "redq":  # REDQLoss clamps alpha to [0.1, 10] by default; SAC does not
        loss = REDQLoss(**common, sub_sample_len=sub_sample_len, min_alpha=1e-8, max_alpha=1e8)
    else:
        loss = SACLoss(**common)
    loss.make_value_estimator(gamma=gamma)
    return loss, ForeachSoftUpdate(loss, tau=tau)


def make_optimizer(
    loss: SACLoss,
    *,
    lr_actor: float = 3e-4,
    lr_critic: float = 3e-4,
    lr_alpha: float = 3e-4,
    actor_eps: float = 1e-8,
) -> torch.optim.Adam:
    """One Adam over three parameter groups (actor, critics, log alpha), each with its own learning rate.

    ``actor_eps`` is the actor group's Adam epsilon: Adam moves every weight by about ``lr`` per step however
    small its gradient, unless the gradient is below ``eps``; a larger value turns the actor's update into
    plain gradient steps where the critic's action gradient is tiny.

    ``foreach=True``: the multi-tensor implementation (PyTorch picks the per-tensor loop on CPU otherwise),
    the same arithmetic in fewer kernel launches.
    """
    for name, lr in (("lr_actor", lr_actor), ("lr_critic", lr_critic), ("lr_alpha", lr_alpha)):
        if not lr > 0:
            raise ValueError(f"{name}: expected a learning rate > 0, got {lr}")
    if not actor_eps > 0:
        raise ValueError(f"actor_eps: expected > 0, got {actor_eps}")
    groups = [
        {"params": list(loss.actor_network_params.flatten_keys().values()), "lr": lr_actor, "eps": actor_eps},
        {"params": list(loss.qvalue_network_params.flatten_keys().values()), "lr": lr_critic},
        {"params": [loss.log_alpha], "lr": lr_alpha},
    ]
    return torch.optim.Adam(groups, foreach=True)


def update(
    batch: TensorDictBase,
    loss: SACLoss,
    optimizer: torch.optim.Optimizer,
    target_updater: SoftUpdate,
    train_actor: bool = True,
) -> TensorDictBase:
    """One SAC update on a replay batch: losses, one backward of their sum, Adam step, Polyak update.

    The three losses depend on disjoint parameter sets (the actor loss reads detached Q parameters, the
    alpha loss a detached log-probability), so the summed backward equals three separate ones.
    ``train_actor=False`` steps the critics only (the critic burn-in of residual RL, Silver et al. 2018:
    the residual stays at its initial, near-zero mean until the critic has seen the nominal's outcomes).

    Returns:
        the detached losses, ``alpha`` and ``entropy`` (scalars).
    """
    out = loss(batch)
    total = out["loss_qvalue"]
    if train_actor:
        total = total + out["loss_actor"] + out["loss_alpha"]
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    optimizer.step()
    target_updater.step()
    return out.detach()


@dataclass
class SACAgent:
    """The pieces of one SAC learner, kept together for the loop and the checkpoints."""

    actor: ProbabilisticActor
    qvalue: ValueOperator
    loss: SACLoss
    target_updater: SoftUpdate
    optimizer: torch.optim.Optimizer
    actor_ema: float = 0.0
    eval_actor: ProbabilisticActor | None = None

    def __post_init__(self):
        if not 0.0 <= self.actor_ema < 1.0:
            raise ValueError(f"actor_ema: expected a Polyak factor in [0, 1), got {self.actor_ema!r}")
        if self.eval_actor is None:
            self.eval_actor = copy.deepcopy(self.actor) if self.actor_ema > 0 else self.actor
        self._ema_leaves = None

    def _ema_step(self) -> None:
        """``eval_actor <- (1 - actor_ema) eval_actor + actor_ema actor`` (Polyak average of the weights)."""
        if self.eval_actor is self.actor:
            return
        if self._ema_leaves is None:
            live = TensorDict.from_module(self.actor).flatten_keys()
            ema = TensorDict.from_module(self.eval_actor).flatten_keys()
            keys = sorted(live.keys())
            self._ema_leaves = ([ema[k].data for k in keys], [live[k].data for k in keys])
        targets, sources = self._ema_leaves
        torch._foreach_lerp_(targets, sources, self.actor_ema)

    @classmethod
    def build(
        cls,
        observation: int | TensorSpec | Composite,
        action_spec: TensorSpec,
        *,
        hidden: Sequence[int] = (128, 128),
        actor_hidden: Sequence[int] | None = None,
        gamma: float = 0.99,
        tau: float = 0.005,
        alpha_init: float = 1.0,
        lr_actor: float = 3e-4,
        lr_critic: float = 3e-4,
        lr_alpha: float = 3e-4,
        loss_function: str = "l2",
        init_scale: float = 1.0,
        scale_lb: float = 1e-4,
        init_weight: float = 1e-3,
        target_entropy: float | str = "auto",
        critic_layer_norm: bool = False,
        critic: str = "mlp",
        critic_extra: tuple[str, int] | None = None,
        actor_ema: float = 0.0,
        actor_eps: float = 1e-8,
        ensemble: str = "sac",
        num_qvalue_nets: int = 2,
        sub_sample_len: int = 2,
        obs_key: str = "observation",
        deactivate_vmap: bool = False,
    ) -> SACAgent:
        """Actor, twin critics, loss, Polyak target update and Adam; ``actor_ema > 0`` also keeps a Polyak
        average of the actor's weights (``eval_actor``, the policy that is evaluated and deployed)."""
        actor, qvalue = make_sac_agent(
            observation,
            action_spec,
            hidden,
            obs_key=obs_key,
            init_scale=init_scale,
            scale_lb=scale_lb,
            init_weight=init_weight,
            critic_layer_norm=critic_layer_norm,
            critic=critic,
            critic_extra=critic_extra,
            actor_hidden=actor_hidden,
        )
        loss, updater = make_loss(
            actor,
            qvalue,
            gamma=gamma,
            tau=tau,
            alpha_init=alpha_init,
            loss_function=loss_function,
            target_entropy=target_entropy,
            deactivate_vmap=deactivate_vmap,
            ensemble=ensemble,
            num_qvalue_nets=num_qvalue_nets,
            sub_sample_len=sub_sample_len,
        )
        optimizer = make_optimizer(
            loss, lr_actor=lr_actor, lr_critic=lr_critic, lr_alpha=lr_alpha, actor_eps=actor_eps
        )
        return cls(actor, qvalue, loss, updater, optimizer, actor_ema=actor_ema)

    def update(self, batch: TensorDictBase, train_actor: bool = True) -> TensorDictBase:
        """One SAC update, see :func:`update`, then the actor average (when ``actor_ema > 0``)."""
        out = update(batch, self.loss, self.optimizer, self.target_updater, train_actor)
        if train_actor:
            self._ema_step()
        return out

    def state_dict(self) -> dict:
        """Loss module (actor, critics, target nets, log alpha), optimiser state and the actor average."""
        state = {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict()}
        if self.eval_actor is not self.actor:
            state["eval_actor"] = self.eval_actor.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        if self.eval_actor is not self.actor:
            if "eval_actor" not in state:
                raise ValueError("agent state: actor_ema > 0 but the checkpoint has no 'eval_actor'")
            self.eval_actor.load_state_dict(state["eval_actor"])
