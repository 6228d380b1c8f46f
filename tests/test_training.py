"""Unit tests of torchrl_residual.training: agent, update, replay, checkpoints, config validation."""

from __future__ import annotations

import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import MissingConfigException
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Bounded
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_residual.training import (
    SACAgent,
    load_checkpoint,
    make_replay_buffer,
    save_checkpoint,
    validate_config,
)
from torchrl_residual.training.checkpoint import rng_state, set_rng_state
from torchrl_residual.training.envs import fit_nominal, make_training_env
from torchrl_residual.training.replay import prepare_for_replay

ROOT = Path(__file__).resolve().parents[1]
CONF = str(ROOT / "conf")
SPEC = Bounded(-1.0, 1.0, shape=(6,))


def _cfg(*overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("config", overrides=list(overrides))


def _batch(n=100, obs=7, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(n, obs, generator=g),
            "action": torch.rand(n, 6, generator=g) * 2 - 1,
            "next": {
                "observation": torch.randn(n, obs, generator=g),
                "reward": torch.randn(n, 1, generator=g),
                "done": torch.zeros(n, 1, dtype=torch.bool),
                "terminated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def test_initial_residual_mean_is_near_zero():
    torch.manual_seed(0)
    agent = SACAgent.build(7, SPEC)
    td = TensorDict({"observation": torch.randn(256, 7) * 0.2}, [256])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        action = agent.actor(td)["action"]
    assert action.shape == (256, 6)
    assert action.abs().max() < 0.01  # the residual starts at the nominal
    assert torch.allclose(td["scale"], torch.ones(()), atol=0.02)  # initial std 1 before the tanh
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        sampled = agent.actor(td.clone())["action"]
    assert sampled.std() > 0.3 and sampled.abs().max() <= 1.0  # exploration noise, inside the box


def test_network_sizes_match_the_paper():
    agent = SACAgent.build(8, SPEC)
    actor_linear = [m for m in agent.actor.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in actor_linear] == [(8, 128), (128, 128), (128, 12)]
    q_linear = [m for m in agent.qvalue.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in q_linear] == [(14, 128), (128, 128), (128, 1)]
    assert agent.loss.num_qvalue_nets == 2
    assert float(agent.loss.target_entropy) == -6.0
    assert [g["lr"] for g in agent.optimizer.param_groups] == [3e-4, 3e-4, 3e-4]
    assert float(agent.loss.value_estimator.gamma) == pytest.approx(0.99)


def test_one_update_changes_parameters_and_losses_are_finite():
    torch.manual_seed(0)
    agent = SACAgent.build(7, SPEC)
    before = agent.loss.state_dict()
    before = {k: v.clone() for k, v in before.items() if isinstance(v, torch.Tensor)}
    out = agent.update(_batch())
    for key in ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy"):
        assert torch.isfinite(out[key]), key
    after = agent.loss.state_dict()
    changed = {k for k, v in before.items() if not torch.equal(v, after[k])}
    assert any(k.startswith("actor_network_params") for k in changed)
    assert any(k.startswith("qvalue_network_params") for k in changed)
    assert any(k.startswith("target_qvalue_network_params") for k in changed)  # Polyak step
    assert "log_alpha" in changed
    # Polyak: target moved by tau = 0.005 of the gap to the (updated) source
    k_src = next(k for k in changed if k.startswith("qvalue_network_params"))
    k_tgt = "target_" + k_src
    expected = before[k_tgt] + 0.005 * (after[k_src] - before[k_tgt])
    assert torch.allclose(after[k_tgt], expected, atol=1e-7)


def test_agent_rejects_bad_inputs():
    with pytest.raises(ValueError, match="observation"):
        SACAgent.build(0, SPEC)
    with pytest.raises(ValueError, match="action_spec"):
        SACAgent.build(7, Bounded(-1.0, 1.0, shape=(2, 6)))
    with pytest.raises(ValueError, match="lr_actor"):
        SACAgent.build(7, SPEC, lr_actor=0.0)
    with pytest.raises(ValueError, match="gamma"):
        SACAgent.build(7, SPEC, gamma=1.0)
    with pytest.raises(ValueError, match="target_entropy"):
        SACAgent.build(7, SPEC, target_entropy=float("nan"))


def test_target_entropy_auto_is_minus_the_action_dim_and_a_number_overrides_it():
    auto = SACAgent.build(7, SPEC).loss
    assert float(auto.target_entropy) == -6.0
    low = SACAgent.build(7, SPEC, target_entropy=-12).loss
    assert float(low.target_entropy) == -12.0


def _toy_env(*overrides):
    cfg = validate_config(_cfg("env=toy", "residual.nominal_steps=15", *overrides))
    return cfg, make_training_env(cfg, fit_nominal(cfg), seed=0)


def test_replay_buffer_stores_the_6d_residual_not_the_pose():
    torch.manual_seed(0)
    _, env = _toy_env("adaptation=always")
    agent = SACAgent.build(env.observation_spec["observation"], env.full_action_spec_unbatched["action"])
    collector = Collector(
        env,
        agent.actor,
        frames_per_batch=30,
        total_frames=30,
        init_random_frames=30,
        auto_register_policy_transforms=False,
    )
    data = next(iter(collector))
    collector.shutdown()
    rb = make_replay_buffer(batch_size=100)
    rb.extend(prepare_for_replay(data, 6))
    assert len(rb) == 30
    stored = rb[:]
    assert stored["action"].shape == (30, 6)
    assert stored["action"].abs().max() <= 1.0
    assert "env_action" not in stored.keys() and ("next", "env_action") not in stored.keys(True)
    assert torch.equal(stored["action"], data["action"])
    # the env executed a composed 7-D pose, different from the residual
    assert data["next", "env_action"].shape == (30, 7)
    sample = make_replay_buffer(batch_size=8)
    sample.extend(prepare_for_replay(data, 6))
    assert sample.sample()["action"].shape == (8, 6)
    with pytest.raises(ValueError, match="6-D residual"):
        prepare_for_replay(data.set("action", torch.zeros(30, 7)), 6)


def test_replay_buffer_validates_sizes():
    with pytest.raises(ValueError, match="batch_size"):
        make_replay_buffer(batch_size=0)
    with pytest.raises(ValueError, match="size"):
        make_replay_buffer(batch_size=100, size=10)


def test_checkpoint_round_trip_is_exact(tmp_path):
    torch.manual_seed(0)
    agent = SACAgent.build(7, SPEC)
    rb = make_replay_buffer(batch_size=50)
    rb.extend(_batch(120, seed=1))
    for _ in range(3):
        agent.update(rb.sample())
    np.random.seed(4)
    random.seed(5)
    state = {"agent": agent.state_dict(), "replay": rb.state_dict(), "rng": rng_state(), "frames": 300}
    path = save_checkpoint(tmp_path / "checkpoint.pt", state)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]  # no temp file left
    # the original run goes on: other RNG draws, one batch, one update
    expected_draws = (np.random.rand(), random.random())
    batch = rb.sample()
    expected_out = agent.update(batch)
    expected_params = {k: v.clone() for k, v in agent.loss.state_dict().items()}

    torch.manual_seed(999)  # a fresh process: different init, different RNG
    other = SACAgent.build(7, SPEC)
    other_rb = make_replay_buffer(batch_size=50)
    loaded = load_checkpoint(path)
    other.load_state_dict(loaded["agent"])
    other_rb.load_state_dict(loaded["replay"])
    set_rng_state(loaded["rng"])
    assert loaded["frames"] == 300
    sd_saved, sd_loaded = loaded["agent"]["loss"], other.loss.state_dict()
    assert all(torch.equal(sd_saved[k], sd_loaded[k]) for k in sd_saved)
    opt_a, opt_b = loaded["agent"]["optimizer"]["state"], other.optimizer.state_dict()["state"]
    assert opt_a.keys() == opt_b.keys() and len(opt_a) > 0
    assert all(torch.equal(opt_a[i][k], opt_b[i][k]) for i in opt_a for k in opt_a[i])
    assert len(other_rb) == 120 and torch.equal(other_rb[:]["observation"], rb[:]["observation"])
    # the resumed run continues exactly like the original
    assert (np.random.rand(), random.random()) == expected_draws
    other_batch = other_rb.sample()
    assert torch.equal(other_batch["observation"], batch["observation"])
    out = other.update(other_batch)
    assert all(torch.equal(out[k], expected_out[k]) for k in expected_out.keys())
    sd = other.loss.state_dict()
    assert all(torch.equal(sd[k], expected_params[k]) for k in expected_params)


def test_load_checkpoint_rejects_missing_and_foreign_files(tmp_path):
    with pytest.raises(ValueError, match="no checkpoint"):
        load_checkpoint(tmp_path / "nope.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        load_checkpoint(tmp_path / "bad.pt")
    torch.save({"a": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a training checkpoint"):
        load_checkpoint(tmp_path / "other.pt")


@pytest.mark.parametrize(
    "override, key",
    [
        ("total_frames=-1", "total_frames"),
        ("agent.lr_actor=0", "agent.lr_actor"),
        ("agent.lr_critic=-3e-4", "agent.lr_critic"),
        ("agent.batch_size=0", "agent.batch_size"),
        ("eval.episodes=0", "eval.episodes"),
        ("eval.every_frames=0", "eval.every_frames"),
        ("agent.gamma=1.5", "agent.gamma"),
        ("collector.frames_per_batch=0", "collector.frames_per_batch"),
        ("promp.num_basis=1", "promp.num_basis"),
        ("promp.num_basis=many", "promp.num_basis"),
        ("residual.max_delta_pos=0", "residual.max_delta_pos"),
        ("checkpoint.every_frames=-5", "checkpoint.every_frames"),
        ("seed=-1", "seed"),
        ("agent.buffer_size=10", "agent.buffer_size"),
        ("logger.mode=sometimes", "logger.mode"),
        ("agent.target_entropy=high", "agent.target_entropy"),
        ("agent.actor_hidden=[0]", "agent.actor_hidden"),
        ("agent.actor_hidden=64", "agent.actor_hidden"),
    ],
)
def test_config_validation_names_the_key(override, key):
    cfg = _cfg(override)
    with pytest.raises(ValueError, match=f"^{key}:"):
        validate_config(cfg)


def test_default_config_is_valid_and_matches_the_paper():
    cfg = validate_config(_cfg())
    assert cfg["adaptation"]["name"] == "variance" and cfg["env"]["name"] == "ubongo"
    assert cfg["total_frames"] == 6000 and cfg["promp"]["num_basis"] == 10
    assert cfg["agent"]["hidden"] == [128, 128] and cfg["agent"]["batch_size"] == 100
    assert cfg["collector"]["init_random_frames"] == 100 and cfg["agent"]["gamma"] == 0.99
    assert cfg["logger"]["backend"] == "wandb" and cfg["logger"]["mode"] == "offline"


@pytest.mark.parametrize("name", ["nominal", "always", "variance", "distance", "time", "delayed"])
def test_every_adaptation_instantiates_its_gate(name):
    from hydra.utils import instantiate

    from torchrl_residual import transforms

    cfg = validate_config(_cfg(f"adaptation={name}"))
    gate = instantiate(cfg["adaptation"]["gate"])
    assert isinstance(gate, transforms.Gate)
    assert cfg["adaptation"]["learn"] is (name != "nominal")


def test_unknown_adaptation_fails_with_hydras_list():
    with pytest.raises(MissingConfigException) as err:
        _cfg("adaptation=bogus")
    message = str(err.value)
    assert "bogus" in message
    for option in ("nominal", "always", "variance", "distance", "time", "delayed"):
        assert option in message


def test_train_py_help_lists_the_groups():
    out = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "--help"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    for group in ("adaptation", "env", "agent", "logger"):
        assert f"{group}:" in out.stdout
    for option in ("variance", "distance", "wandb", "csv", "ubongo"):
        assert option in out.stdout


if __name__ == "__main__":
    pytest.main([__file__, "-q"])


def test_observation_is_the_pose_relative_to_the_goal_in_scaled_units():
    scales = ("residual.obs_position_scale=0.01", "residual.obs_orientation_scale=0.02")
    _, env = _toy_env("adaptation=always", *scales)
    td = env.rollout(5)
    goal = torch.tensor([0, 0, 0, 1, 0, 0, 0.0])  # toy env: goal at the origin (identity), no grasp
    pose = td["ee_pose"]
    expected = torch.cat([(pose[:, :3] - goal[:3]) / 0.01, (pose[:, 3:] - goal[3:]) / 0.02], -1)
    torch.testing.assert_close(td["observation"][:, :7], expected)
    torch.testing.assert_close(td["observation"][:, 7], td["phase"][:, 0])


def test_reward_scale_touches_only_the_stored_reward():
    """SAC's reward scale: the replay copy is scaled, the collected data (and logged returns) are not."""
    import torch
    from tensordict import TensorDict

    from torchrl_residual.training.replay import prepare_for_replay

    data = TensorDict({"action": torch.zeros(4, 6), ("next", "reward"): -torch.ones(4, 1)}, batch_size=[4])
    stored = prepare_for_replay(data, 6, reward_scale=0.1)
    assert torch.allclose(stored["next", "reward"], torch.full((4, 1), -0.1))
    assert torch.equal(data["next", "reward"], -torch.ones(4, 1))  # logged returns keep the paper's reward


def test_observation_position_scale_per_axis():
    _, env = _toy_env("adaptation=always", "residual.obs_position_scale=[0.002,0.004,0.01]")
    td = env.rollout(3)
    expected = td["ee_pose"][:, :3] / torch.tensor([0.002, 0.004, 0.01])  # toy goal at the origin
    torch.testing.assert_close(td["observation"][:, :3], expected)
    from torchrl_residual.training.config import validate_config

    for bad in ("[0.01,0.01]", "[0.01,0,0.01]", "[a,b,c]"):
        with pytest.raises(ValueError, match=r"residual\.obs_position_scale"):
            validate_config(_cfg("env=toy", f"residual.obs_position_scale={bad}"))
