"""Options of the residual SAC learner: n-step targets, gated-only replay, exploration, LayerNorm."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_residual.training.agent import SACAgent, make_sac_agent
from torchrl_residual.training.exploration import CorrelatedExploration
from torchrl_residual.training.replay import (
    action_penalty,
    n_step_returns,
    potential_shaping,
    prepare_for_replay,
)


def _trajectory(T: int = 8, terminal: int | None = 4) -> TensorDict:
    """Observations 0..T-1, rewards r_t = t, one termination at ``terminal``."""
    term = torch.zeros(T, 1, dtype=torch.bool)
    if terminal is not None:
        term[terminal] = True
    return TensorDict(
        {
            "observation": torch.arange(T, dtype=torch.float32).unsqueeze(-1),
            "action": torch.zeros(T, 6),
            "beta": (torch.arange(T) >= 2).float().unsqueeze(-1),
            "next": {
                "observation": torch.arange(1, T + 1, dtype=torch.float32).unsqueeze(-1),
                "reward": torch.arange(T, dtype=torch.float32).unsqueeze(-1),
                "done": term.clone(),
                "terminated": term.clone(),
                "truncated": torch.zeros(T, 1, dtype=torch.bool),
            },
        },
        batch_size=[T],
    )


def test_n_step_returns_sum_discounted_rewards_and_stop_at_the_termination():
    data = _trajectory()
    out = n_step_returns(data, gamma=0.5, n_steps=3)
    # t = 0: 0 + 0.5 * 1 + 0.25 * 2; t = 2 reaches the termination at 4; t = 5..7 stop at the batch end
    expected = torch.tensor([1.0, 2.75, 4.5, 5.0, 4.0, 9.75, 9.5, 7.0])
    torch.testing.assert_close(out["next", "reward"].squeeze(-1), expected)
    next_obs = torch.tensor([3.0, 4, 5, 5, 5, 8, 8, 8])
    torch.testing.assert_close(out["next", "observation"].squeeze(-1), next_obs)
    assert out["steps_to_next_obs"].reshape(-1).tolist() == [3, 3, 3, 2, 1, 3, 2, 1]
    # a window that reaches the insertion does not bootstrap from the terminal observation
    assert out["next", "terminated"].squeeze(-1).tolist() == [0, 0, 1, 1, 1, 0, 0, 0]
    assert torch.equal(data["next", "reward"].squeeze(-1), torch.arange(8.0))  # the input is left alone


def test_one_step_returns_are_the_identity_and_bad_n_fails():
    data = _trajectory()
    assert n_step_returns(data, 0.99, 1) is data
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="n_steps"):
            n_step_returns(data, 0.99, bad)


def test_n_step_target_uses_gamma_to_the_steps_taken():
    """SACLoss's TD(0) estimator discounts the bootstrap by gamma ** steps_to_next_obs."""
    agent = SACAgent.build(1, Bounded(-1.0, 1.0, shape=(6,)), hidden=(8, 8), gamma=0.5)
    data = n_step_returns(_trajectory(), 0.5, 3)
    next_value = torch.full((8, 1), 10.0)
    target = agent.loss.value_estimator.value_estimate(data, next_value=next_value)
    steps = data["steps_to_next_obs"].reshape(-1, 1).float()
    alive = (~data["next", "terminated"]).float()
    torch.testing.assert_close(target, data["next", "reward"] + 0.5**steps * 10.0 * alive)


def test_gated_only_keeps_the_transitions_where_the_residual_acts():
    stored = prepare_for_replay(_trajectory(), 6, gated_only=True)
    assert stored["observation"].squeeze(-1).tolist() == [2.0, 3, 4, 5, 6, 7]
    with pytest.raises(ValueError, match="beta"):
        prepare_for_replay(_trajectory().exclude("beta"), 6, gated_only=True)


def test_correlated_exploration_has_the_actor_marginal_and_the_asked_correlation():
    torch.manual_seed(0)
    actor, _ = make_sac_agent(3, Bounded(-1.0, 1.0, shape=(6,)), init_scale=1.0)
    policy = CorrelatedExploration(actor, rho=0.8)
    pre = []
    for t in range(4000):
        td = TensorDict({"observation": torch.zeros(3), "step_count": torch.tensor([t % 200])}, [])
        pre.append(torch.atanh(policy(td)["action"].clamp(-1 + 1e-6, 1 - 1e-6)))
    pre = torch.stack(pre)  # [T, 6], pre-tanh: loc ~ 0, scale = init_scale = 1
    assert pre.std(0).sub(1.0).abs().max() < 0.12  # marginal N(loc, scale^2): still a sample of the policy
    lag1 = torch.stack([torch.corrcoef(torch.stack([pre[:-1, i], pre[1:, i]]))[0, 1] for i in range(6)])
    assert lag1.sub(0.8).abs().max() < 0.06
    with set_exploration_type(ExplorationType.DETERMINISTIC):  # evaluation: the actor's mean
        td = TensorDict({"observation": torch.zeros(3), "step_count": torch.tensor([5])}, [])
        torch.testing.assert_close(policy(td.clone())["action"], actor(td.clone())["action"])
    with pytest.raises(ValueError, match="rho"):
        CorrelatedExploration(actor, rho=1.0)


def test_correlated_exploration_redraws_the_noise_at_episode_starts():
    torch.manual_seed(1)
    actor, _ = make_sac_agent(3, Bounded(-1.0, 1.0, shape=(6,)))
    policy = CorrelatedExploration(actor, rho=0.999)
    obs = torch.zeros(2, 3)
    first = policy(TensorDict({"observation": obs, "step_count": torch.tensor([[0], [0]])}, [2]))["action"]
    kept = policy(TensorDict({"observation": obs, "step_count": torch.tensor([[1], [0]])}, [2]))["action"]
    assert (kept[0] - first[0]).abs().max() < 0.15  # env 0 continues its noise
    assert (kept[1] - first[1]).abs().max() > 0.15  # env 1 was reset: fresh noise


def test_state_dependent_exploration_is_an_affine_law_of_the_observation_per_episode():
    torch.manual_seed(2)
    actor, _ = make_sac_agent(3, Bounded(-1.0, 1.0, shape=(6,)), init_scale=1.0)
    policy = CorrelatedExploration(actor, rho=0.999999, state_dependent=True)
    obs = torch.randn(40, 3)
    pre = []  # pre-tanh noise of one episode, with loc ~ 0 and scale ~ 1 (the initial actor)
    for t in range(40):
        td = TensorDict({"observation": obs[t], "step_count": torch.tensor([t])}, [])
        pre.append(torch.atanh(policy(td)["action"].clamp(-1 + 1e-6, 1 - 1e-6)))
    features = torch.cat([obs, torch.ones(40, 1)], -1)  # [T, 4]
    target = torch.stack(pre) * features.norm(dim=-1, keepdim=True)  # [T, 6] = features @ W^T
    w = torch.linalg.lstsq(features, target).solution  # [4, 6]
    assert (features @ w - target).abs().max() < 0.05  # one affine law over the whole episode
    assert w.abs().mean() > 0.3  # ... with N(0, 1) weights, not a vanishing one
    # marginal: for a given state the noise is N(0, I), as for SAC's own sample
    many = []
    for _ in range(3000):
        td = TensorDict({"observation": torch.randn(3), "step_count": torch.tensor([0])}, [])
        many.append(torch.atanh(policy(td)["action"].clamp(-1 + 1e-6, 1 - 1e-6)))
    many = torch.stack(many)
    assert many.std(0).sub(1.0).abs().max() < 0.1 and many.mean(0).abs().max() < 0.1
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = TensorDict({"observation": obs[0], "step_count": torch.tensor([5])}, [])
        torch.testing.assert_close(policy(td.clone())["action"], actor(td.clone())["action"])


def test_critic_layer_norm_adds_one_layer_norm_per_hidden_layer():
    _, plain = make_sac_agent(8, Bounded(-1.0, 1.0, shape=(6,)))
    _, normed = make_sac_agent(8, Bounded(-1.0, 1.0, shape=(6,)), critic_layer_norm=True)
    assert not any(isinstance(m, nn.LayerNorm) for m in plain.modules())
    assert [m.normalized_shape for m in normed.modules() if isinstance(m, nn.LayerNorm)] == [(128,), (128,)]


def test_linear_actor_is_affine_before_the_tanh_and_the_critic_keeps_its_hidden_layers():
    torch.manual_seed(0)
    actor, qvalue = make_sac_agent(8, Bounded(-1.0, 1.0, shape=(6,)), actor_hidden=[], init_weight=0.5)
    assert [m.in_features for m in actor.modules() if isinstance(m, nn.Linear)] == [8]
    assert len([m for m in qvalue.modules() if isinstance(m, nn.Linear)]) == 3
    x1, x2 = torch.randn(8), torch.randn(8)

    def loc(x):
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return actor(TensorDict({"observation": x}, []))["loc"]

    # the pre-tanh mean of a mixture of inputs is the mixture of the means
    torch.testing.assert_close(loc(0.3 * x1 + 0.7 * x2), 0.3 * loc(x1) + 0.7 * loc(x2))
    small, _ = make_sac_agent(8, Bounded(-1.0, 1.0, shape=(6,)), actor_hidden=[16])
    assert [m.out_features for m in small.modules() if isinstance(m, nn.Linear)] == [16, 12]
    with pytest.raises(ValueError, match="actor_hidden"):
        make_sac_agent(8, Bounded(-1.0, 1.0, shape=(6,)), actor_hidden=[0])


def test_held_residual_decides_every_k_steps_and_redecides_at_episode_starts():
    from torchrl_residual.training.exploration import HeldResidual

    torch.manual_seed(0)
    actor, _ = make_sac_agent(3, Bounded(-1.0, 1.0, shape=(6,)), init_scale=1.0)
    policy = HeldResidual(actor, hold_steps=3)
    actions = []
    with set_exploration_type(ExplorationType.RANDOM):  # the same observation: only the sample changes
        for step in [0, 1, 2, 3, 4, 0, 1]:  # an episode ends after step 4
            td = TensorDict({"observation": torch.zeros(3), "step_count": torch.tensor([step])}, [])
            actions.append(policy(td)["action"])
    same = [bool(torch.equal(actions[i], actions[i - 1])) for i in range(1, len(actions))]
    assert same == [True, True, False, True, False, True]  # new decisions at steps 3 and 0 only
    with pytest.raises(ValueError, match="hold_steps"):
        HeldResidual(actor, hold_steps=0)


def test_decision_transitions_keep_the_decision_steps_with_k_step_returns():
    from torchrl_residual.training.replay import decision_transitions

    data = _trajectory(terminal=None)
    data.set("step_count", torch.arange(8).unsqueeze(-1))
    out = decision_transitions(data, gamma=0.5, n_steps=1, hold_steps=3)
    assert out["step_count"].reshape(-1).tolist() == [0, 3, 6]
    # r_t = t: 0 + 0.5 * 1 + 0.25 * 2, 3 + 0.5 * 4 + 0.25 * 5, and 6 + 0.5 * 7 where the batch ends
    torch.testing.assert_close(out["next", "reward"].reshape(-1), torch.tensor([1.0, 6.25, 9.5]))
    torch.testing.assert_close(out["next", "observation"].reshape(-1), torch.tensor([3.0, 6.0, 8.0]))
    assert decision_transitions(data, 0.5, 1, 1)["step_count"].numel() == 8


def _sac_batch(n: int = 100) -> TensorDict:
    return TensorDict(
        {
            "observation": torch.randn(n, 8),
            "action": torch.rand(n, 6) * 2 - 1,
            "next": {
                "observation": torch.randn(n, 8),
                "reward": torch.randn(n, 1),
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def test_actor_ema_is_a_polyak_average_of_the_actor_weights_and_is_checkpointed():
    torch.manual_seed(0)
    agent = SACAgent.build(8, Bounded(-1.0, 1.0, shape=(6,)), actor_ema=0.1)
    assert agent.eval_actor is not agent.actor
    before = TensorDict.from_module(agent.eval_actor).clone()
    agent.update(_sac_batch())
    live, ema = TensorDict.from_module(agent.actor), TensorDict.from_module(agent.eval_actor)
    for key in live.keys(True, True):
        torch.testing.assert_close(ema[key], 0.9 * before[key] + 0.1 * live[key])
    assert not torch.equal(ema[key], live[key])
    restored = SACAgent.build(8, Bounded(-1.0, 1.0, shape=(6,)), actor_ema=0.1)
    restored.load_state_dict(agent.state_dict())
    assert (TensorDict.from_module(restored.eval_actor) == ema).all()
    plain = SACAgent.build(8, Bounded(-1.0, 1.0, shape=(6,)))
    assert plain.eval_actor is plain.actor and "eval_actor" not in plain.state_dict()
    with pytest.raises(ValueError, match="eval_actor"):
        restored.load_state_dict(plain.state_dict())
    with pytest.raises(ValueError, match="actor_ema"):
        SACAgent.build(8, Bounded(-1.0, 1.0, shape=(6,)), actor_ema=1.0)


def test_extra_observation_poses_are_appended_and_normalised_around_the_goal():
    from test_training import _cfg, _toy_env

    from torchrl_residual.training.config import validate_config

    _, env = _toy_env("adaptation=always", "residual.extra_obs_poses=[nominal_pose]")
    td = env.rollout(5)
    goal = torch.tensor([0, 0, 0, 1, 0, 0, 0.0])  # toy env: identity goal, no grasp
    assert td["observation"].shape[-1] == 15  # ee_pose, nominal_pose, phase
    nominal = td["nominal_pose"]
    expected = torch.cat([(nominal[:, :3] - goal[:3]) / 0.01, (nominal[:, 3:] - goal[3:]) / 0.01], -1)
    torch.testing.assert_close(td["observation"][:, 7:14], expected)
    torch.testing.assert_close(td["observation"][:, 14], td["phase"][:, 0])
    with pytest.raises(ValueError, match="residual.extra_obs_poses"):
        validate_config(_cfg("env=toy", "residual.extra_obs_poses=[interest_pose]"))


@pytest.mark.parametrize(
    "override, key",
    [
        ("agent.n_steps=0", "agent.n_steps"),
        ("agent.noise_correlation=1.0", "agent.noise_correlation"),
        ("agent.state_dependent_noise=maybe", "agent.state_dependent_noise"),
        ("agent.actor_ema=-0.1", "agent.actor_ema"),
        ("agent.gated_only=3", "agent.gated_only"),
        ("agent.critic_layer_norm=maybe", "agent.critic_layer_norm"),
        ("residual.hold_steps=0", "residual.hold_steps"),
        ("agent.critic=quadratic", "agent.critic"),
        ("agent.actor_eps=0", "agent.actor_eps"),
        ("residual.rate=-1", "residual.rate"),
        ("agent.ensemble=mean", "agent.ensemble"),
        ("agent.num_qvalue_nets=1", "agent.num_qvalue_nets"),
        ("agent.potential_shaping=1.0", "agent.potential_shaping"),
        ("agent.action_penalty=-1", "agent.action_penalty"),  # the toy env has no paper reward
    ],
)
def test_option_validation_names_the_key(override, key):
    from test_training import _cfg

    from torchrl_residual.training.config import validate_config

    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        validate_config(_cfg("env=toy", override))


def test_dueling_critic_splits_state_value_and_action_advantage():
    from torchrl_residual.training.agent import DuelingQ

    torch.manual_seed(0)
    _, qvalue = make_sac_agent(8, Bounded(-1.0, 1.0, shape=(6,)), critic="dueling")
    net = qvalue.module
    assert isinstance(net, DuelingQ)
    obs = torch.randn(5, 8)
    q0 = qvalue(TensorDict({"observation": obs, "action": torch.zeros(5, 6)}, [5]))["state_action_value"]
    torch.testing.assert_close(q0, net.value(obs))  # Q(s, 0) = V(s)
    action = torch.rand(5, 6, requires_grad=True)
    grad_a = torch.autograd.grad(net(obs, action).sum(), action)[0]
    with torch.no_grad():  # changing V leaves dQ/da unchanged
        for p in net.value.parameters():
            p.add_(1.0)
    torch.testing.assert_close(torch.autograd.grad(net(obs, action).sum(), action)[0], grad_a)
    with pytest.raises(ValueError, match="critic"):
        make_sac_agent(8, Bounded(-1.0, 1.0, shape=(6,)), critic="quadratic")


def test_actor_eps_goes_to_the_actor_group_only():
    agent = SACAgent.build(8, Bounded(-1.0, 1.0, shape=(6,)), actor_eps=1e-3)
    assert [g["eps"] for g in agent.optimizer.param_groups] == [1e-3, 1e-8, 1e-8]


def test_privileged_critic_reads_the_simulator_state_and_the_actor_does_not():
    from test_training import _cfg

    from torchrl_residual.training.config import validate_config
    from torchrl_residual.training.envs import fit_nominal, make_training_env

    cfg = validate_config(_cfg("agent.privileged_critic=true", "logger=none"))
    env = make_training_env(cfg, fit_nominal(cfg), seed=0)
    td = env.reset()
    assert td["privileged_state"].shape == (21,)
    actor, qvalue = make_sac_agent(
        env.observation_spec["observation"],
        env.full_action_spec_unbatched["action"],
        critic_extra=("privileged_state", 21),
    )
    assert list(qvalue.in_keys) == ["observation", "privileged_state", "action"]
    assert "privileged_state" not in actor.in_keys
    td = actor(td)
    assert qvalue(td)["state_action_value"].shape == (1,)
    env.close()
    with pytest.raises(ValueError, match="agent.privileged_critic"):
        validate_config(_cfg("env=toy", "agent.privileged_critic=true"))


def test_potential_shaping_adds_the_discounted_potential_difference_and_zero_at_termination():
    data = _trajectory(T=6, terminal=3)
    data.set("x", torch.arange(6.0).unsqueeze(-1))  # potential Phi(x) = 10 x
    data.set(("next", "x"), torch.arange(1.0, 7.0).unsqueeze(-1))
    out = potential_shaping(data, lambda x: 10 * x.squeeze(-1), gamma=0.5, key="x")
    r = torch.arange(6.0)
    phi, phi_next = 10 * torch.arange(6.0), 10 * torch.arange(1.0, 7.0)
    alive = torch.tensor([1.0, 1, 1, 0, 1, 1])
    torch.testing.assert_close(out["next", "reward"].squeeze(-1), r + 0.5 * alive * phi_next - phi)
    assert torch.equal(data["next", "reward"].squeeze(-1), r)  # the collected batch keeps the paper's reward
    # telescoping: the shaped discounted return of a whole episode is the unshaped one minus Phi(s_0)
    g = 0.5 ** torch.arange(4.0)
    torch.testing.assert_close((g * out["next", "reward"][:4, 0]).sum(), (g * r[:4]).sum() - phi[0])
    with pytest.raises(ValueError, match="interest_pose"):
        potential_shaping(data, lambda x: x, 0.5)


def test_reward_potential_is_the_value_of_staying_under_the_env_reward():
    from test_training import _cfg

    from torchrl_residual.envs.task import pose_reward
    from torchrl_residual.training.config import validate_config
    from torchrl_residual.training.envs import fit_nominal, make_training_env, reward_potential

    cfg = validate_config(_cfg("agent.potential_shaping=0.5", "agent.gamma=0.9", "logger=none"))
    env = make_training_env(cfg, fit_nominal(cfg), seed=0)
    pose = env.reset()["interest_pose"]
    base = env.base_env
    expected = 0.5 / 0.1 * pose_reward(pose, base.goal_pose, base.config.reward.w_p, base.config.reward.w_q)
    torch.testing.assert_close(reward_potential(cfg, env)(pose), expected)
    assert float(expected) < 0
    cfg["agent"]["potential_shaping"] = 0.0
    assert reward_potential(cfg, env) is None
    env.close()


def test_redq_ensemble_trains_every_critic_and_the_actor_on_their_mean():
    torch.manual_seed(0)
    agent = SACAgent.build(
        8, Bounded(-1.0, 1.0, shape=(6,)), ensemble="redq", num_qvalue_nets=5, alpha_init=0.01
    )
    assert agent.loss.num_qvalue_nets == 5 and agent.loss.sub_sample_len == 2
    batch = TensorDict(
        {
            "observation": torch.randn(32, 8),
            "action": torch.rand(32, 6) * 2 - 1,
            "next": {
                "observation": torch.randn(32, 8),
                "reward": torch.randn(32, 1),
                "done": torch.zeros(32, 1, dtype=torch.bool),
                "terminated": torch.zeros(32, 1, dtype=torch.bool),
            },
        },
        [32],
    )
    before = agent.loss.qvalue_network_params.clone()
    out = agent.update(batch)
    assert out["state_action_value_actor"].shape == (5, 32)
    for leaf in (agent.loss.qvalue_network_params - before).values(True, True):
        assert (leaf.flatten(1).abs().sum(1) > 0).all()  # each of the 5 critics was stepped
    assert float(agent.loss.alpha) == pytest.approx(0.01, rel=1e-2)  # not clamped to REDQLoss's [0.1, 10]
    with pytest.raises(ValueError, match="sub_sample_len"):
        SACAgent.build(8, Bounded(-1.0, 1.0, shape=(6,)), ensemble="redq", num_qvalue_nets=2)
    with pytest.raises(ValueError, match="num_qvalue_nets"):
        SACAgent.build(8, Bounded(-1.0, 1.0, shape=(6,)), num_qvalue_nets=1)


def test_action_penalty_subtracts_the_squared_residual_from_the_stored_reward():
    data = _trajectory(T=4, terminal=None)
    data.set("action", torch.tensor([[0.0] * 6, [1.0] + [0.0] * 5, [0.5] * 6, [-1.0] * 6]))
    out = action_penalty(data, 0.1)
    torch.testing.assert_close(
        out["next", "reward"].squeeze(-1), torch.tensor([0.0, 0.9, 2.0 - 0.15, 3 - 0.6])
    )
    assert torch.equal(data["next", "reward"].squeeze(-1), torch.arange(4.0))
    assert action_penalty(data, 0.0) is data
    with pytest.raises(ValueError, match="action_penalty"):
        action_penalty(data, -1.0)
