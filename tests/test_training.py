"""Unit tests of torchrl_residual.training: SAC learner, replay, checkpoints, typed config."""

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
    SACConfig,
    SACLearner,
    load_checkpoint,
    make_replay_buffer,
    make_sac_modules,
    save_checkpoint,
    validate_config,
)
from torchrl_residual.training.checkpoint import rng_state, set_rng_state
from torchrl_residual.training.config import SACDirectionalConfig
from torchrl_residual.training.envs import fit_nominal, make_training_env
from torchrl_residual.training.replay import prepare_for_replay

ROOT = Path(__file__).resolve().parents[1]
CONF = str(ROOT / "conf")
SPEC = Bounded(-1.0, 1.0, shape=(6,))


def _cfg(*overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("config", overrides=list(overrides))


def _toy_env(*overrides):
    cfg = validate_config(_cfg("env=toy", "residual.nominal_steps=15", *overrides))
    return cfg, make_training_env(cfg, fit_nominal(cfg), seed=0)


def _learner(seed=0, **agent):
    torch.manual_seed(seed)
    return SACLearner(SACConfig(**{"buffer_size": 1000, **agent}), 8, SPEC)


def _batch(n=100, obs=8, seed=0):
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
    actor, _ = make_sac_modules(SACConfig(), 7, SPEC)
    td = TensorDict({"observation": torch.randn(256, 7) * 0.2}, [256])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        action = actor(td)["action"]
    assert action.shape == (256, 6)
    assert action.abs().max() < 0.01  # the residual starts at the nominal
    assert torch.allclose(td["scale"], torch.ones(()), atol=0.02)  # initial std 1 before the tanh
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        sampled = actor(td.clone())["action"]
    assert sampled.std() > 0.3 and sampled.abs().max() <= 1.0  # exploration noise, inside the box


def test_network_sizes_match_the_paper():
    learner = _learner()
    actor_linear = [m for m in learner.actor.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in actor_linear] == [(8, 128), (128, 128), (128, 12)]
    q_linear = [m for m in learner.qvalue.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in q_linear] == [(14, 128), (128, 128), (128, 1)]
    assert learner.loss.num_qvalue_nets == 2
    assert float(learner.loss.target_entropy) == -6.0
    assert [g["lr"] for g in learner.optimizer.param_groups] == [3e-4]
    assert float(learner.loss.value_estimator.gamma) == pytest.approx(0.99)
    # one Adam over actor, both critics and log alpha; the target critics are not optimised
    optimised = {id(p) for g in learner.optimizer.param_groups for p in g["params"]}
    assert id(learner.loss.log_alpha) in optimised
    targets = learner.loss.target_qvalue_network_params.flatten_keys().values()
    assert not any(id(t) in optimised for t in targets)
    assert len(optimised) == 6 + 6 + 1  # weights and biases of 3 actor layers, of 3 critic layers (both
    # critics stacked in one tensor per leaf), log alpha


def test_one_update_changes_parameters_and_losses_are_finite():
    learner = _learner()
    before = {k: v.clone() for k, v in learner.loss.state_dict().items() if isinstance(v, torch.Tensor)}
    out = learner.update(_batch())
    for key in ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy"):
        assert torch.isfinite(out[key]), key
    after = learner.loss.state_dict()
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


def test_the_multi_tensor_adam_updates_as_the_plain_one_bit_for_bit():
    """SACLearner's Adam runs foreach (one kernel per step over all parameters): 20 updates equal the
    single-tensor Adam's exactly."""
    states = []
    for foreach in (True, False):
        torch.manual_seed(0)
        learner = _learner()
        assert learner.optimizer.defaults["foreach"] is True
        if not foreach:
            learner.optimizer = torch.optim.Adam(learner.loss.parameters(), lr=learner.cfg.lr, foreach=False)
        torch.manual_seed(1)
        for _ in range(20):
            learner.update(_batch())
        states.append(learner.loss.state_dict())
    for key, value in states[0].items():
        assert torch.equal(value, states[1][key]), key


def test_learn_waits_for_the_random_frames_then_updates_once_per_new_frame():
    learner = _learner(init_random_frames=100, batch_size=20)
    assert learner.learn(_batch(60), frames=60) == {} and learner.updates == 0  # still random frames
    metrics = learner.learn(_batch(60, seed=1), frames=120)  # 20 frames past the first 100
    assert learner.updates == 20 and metrics["updates"] == 20.0
    learner.learn(_batch(50, seed=2), frames=170)
    assert learner.updates == 70 and len(learner.replay) == 170


def test_a_fixed_alpha_stays_at_its_initial_value():
    learner = _learner(alpha_init=0.01, fixed_alpha=True, init_random_frames=0)
    learned = _learner(alpha_init=0.01, init_random_frames=0)
    for one in (learner, learned):
        one.learn(_batch(100), 100)
        assert one.updates == 100
    assert float(learner.loss.log_alpha.detach().exp()) == pytest.approx(0.01)  # no entropy-weight loss
    assert float(learned.loss.log_alpha.detach().exp()) != pytest.approx(0.01, rel=1e-3)


def test_sac_modules_reject_a_batched_action_spec():
    with pytest.raises(ValueError, match="action_spec"):
        make_sac_modules(SACConfig(), 7, Bounded(-1.0, 1.0, shape=(2, 6)))


def test_target_entropy_auto_is_minus_the_action_dim_and_a_number_overrides_it():
    assert float(_learner().loss.target_entropy) == -6.0
    assert float(_learner(target_entropy=-12).loss.target_entropy) == -12.0


def test_replay_buffer_stores_the_6d_residual_not_the_pose():
    torch.manual_seed(0)
    _, env = _toy_env("adaptation=always")
    learner = SACLearner(SACConfig(buffer_size=100), 8, env.full_action_spec_unbatched["action"])
    collector = Collector(
        env,
        learner.policy,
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
    learner = _learner(batch_size=50, init_random_frames=0)
    learner.learn(_batch(120, seed=1), frames=120)  # 120 updates
    np.random.seed(4)
    random.seed(5)
    state = {"learner": learner.state_dict(), "rng": rng_state(), "frames": 300}
    path = save_checkpoint(tmp_path / "checkpoint.pt", state)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]  # no temp file left
    # the original run goes on: other RNG draws, one batch, one update
    expected_draws = (np.random.rand(), random.random())
    batch = learner.replay.sample()
    expected_out = learner.update(batch)
    expected_params = {k: v.clone() for k, v in learner.loss.state_dict().items()}

    other = _learner(seed=999, batch_size=50, init_random_frames=0)  # a fresh process: other init and RNG
    loaded = load_checkpoint(path)
    other.load_state_dict(loaded["learner"])
    set_rng_state(loaded["rng"])
    assert loaded["frames"] == 300 and other.updates == 120
    sd_saved, sd_loaded = loaded["learner"]["loss"], other.loss.state_dict()
    assert all(torch.equal(sd_saved[k], sd_loaded[k]) for k in sd_saved)
    opt_a, opt_b = loaded["learner"]["optimizer"]["state"], other.optimizer.state_dict()["state"]
    assert opt_a.keys() == opt_b.keys() and len(opt_a) > 0
    assert all(torch.equal(opt_a[i][k], opt_b[i][k]) for i in opt_a for k in opt_a[i])
    assert len(other.replay) == 120 and torch.equal(
        other.replay[:]["observation"], learner.replay[:]["observation"]
    )
    # the resumed run continues exactly like the original
    assert (np.random.rand(), random.random()) == expected_draws
    other_batch = other.replay.sample()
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
        ("agent.lr=0", "agent.lr"),
        ("agent.batch_size=0", "agent.batch_size"),
        ("eval.episodes=0", "eval.episodes"),
        ("eval.every_frames=0", "eval.every_frames"),
        ("agent.gamma=1.5", "agent.gamma"),
        ("agent.hidden=[]", "agent.hidden"),
        ("agent.hidden=[128,0]", "agent.hidden"),
        ("collector.frames_per_batch=0", "collector.frames_per_batch"),
        ("promp.num_basis=1", "promp.num_basis"),
        ("promp.num_basis=many", "promp.num_basis"),
        ("residual.max_delta_pos=0", "residual.max_delta_pos"),
        ("residual.max_delta_rot=4", "residual.max_delta_rot"),
        ("checkpoint.every_frames=-5", "checkpoint.every_frames"),
        ("seed=-1", "seed"),
        ("agent.buffer_size=10", "agent.buffer_size"),
        ("logger.mode=sometimes", "logger.mode"),
        ("agent.target_entropy=high", "agent.target_entropy"),
        ("eval.new_starts=-1", "eval.new_starts"),
        ("adaptation.gate.eps=0", "adaptation.gate.eps"),
        ("+adaptation.gate.bogus=1", "adaptation.gate"),
        ("env.config.gains=wobbly", "env.config"),
    ],
)
def test_config_validation_names_the_key(override, key):
    cfg = _cfg(override)
    with pytest.raises(ValueError, match=f"^{key}:"):
        validate_config(cfg)


def test_the_default_learner_is_sac_steered_by_the_directional_term():
    cfg = validate_config(_cfg())
    assert cfg.adaptation.name == "variance" and cfg.agent.name == "sac_directional"
    assert cfg.agent.weight == 1000.0 and cfg.agent.fixed_alpha and cfg.agent.alpha_init == 0.001
    assert cfg.agent.init_scale == 0.1 and cfg.agent.init_random_frames == 0 and cfg.agent.lr == 1e-3
    assert cfg.eval.new_starts == 40 and cfg.eval.new_seed == 7000
    assert cfg.agent == SACDirectionalConfig()  # the YAML and the dataclass defaults agree


def test_agent_sac_matches_the_paper():
    cfg = validate_config(_cfg("agent=sac"))
    assert cfg.adaptation.name == "variance" and cfg.env.name == "ubongo"
    assert cfg.total_frames == 6000 and cfg.promp.num_basis == 10
    assert cfg.agent == SACConfig()  # the YAML and the dataclass defaults agree
    assert not cfg.agent.fixed_alpha
    assert cfg.agent.hidden == [128, 128] and cfg.agent.batch_size == 100 and cfg.agent.lr == 3e-4
    assert cfg.agent.init_random_frames == 100 and cfg.agent.gamma == 0.99
    assert cfg.logger.backend == "wandb" and cfg.logger.mode == "offline"


def test_sac_yaml_holds_the_papers_keys_only():
    from dataclasses import fields

    from omegaconf import OmegaConf

    yaml_keys = set(OmegaConf.load(ROOT / "conf" / "agent" / "sac.yaml").keys()) - {"defaults"}
    assert yaml_keys == {f.name for f in fields(SACConfig)}
    assert len(yaml_keys) <= 15


def test_a_plain_mapping_takes_the_defaults_and_unknown_keys_are_named():
    cfg = validate_config({"agent": {"name": "sac", "lr": 1e-3}, "env": {"name": "toy", "video": None}})
    assert cfg.agent.lr == 1e-3 and cfg.agent.gamma == 0.99 and cfg.eval.episodes == 10
    assert cfg.adaptation.gate["_target_"].endswith("VarianceGate")
    assert validate_config(cfg) == cfg  # a TrainConfig round-trips
    with pytest.raises(ValueError, match=r"^agent\.bogus:"):
        validate_config({"agent": {"bogus": 1}})
    with pytest.raises(ValueError, match=r"^agent\.gamma:"):
        validate_config({"agent": {"gamma": "high"}})
    with pytest.raises(ValueError, match=r"^agent\.name:"):
        validate_config({"agent": {"name": "ppo"}})


@pytest.mark.parametrize("name", ["nominal", "always", "variance", "distance", "time", "delayed"])
def test_every_adaptation_instantiates_its_gate(name):
    from hydra.utils import instantiate

    from torchrl_residual import transforms

    cfg = validate_config(_cfg(f"adaptation={name}"))
    gate = instantiate(cfg.adaptation.gate)
    assert isinstance(gate, transforms.Gate)
    assert cfg.adaptation.learn is (name != "nominal")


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


def test_observation_is_the_pose_relative_to_the_goal_in_scaled_units():
    scales = ("residual.obs_position_scale=[0.01,0.02,0.01]", "residual.obs_orientation_scale=0.02")
    _, env = _toy_env("adaptation=always", *scales)
    td = env.rollout(5)
    goal = torch.tensor([0, 0, 0, 1, 0, 0, 0.0])  # toy env: goal at the origin (identity), no grasp
    pose = td["ee_pose"]
    position_scale = torch.tensor([0.01, 0.02, 0.01])  # per axis
    expected = torch.cat([(pose[:, :3] - goal[:3]) / position_scale, (pose[:, 3:] - goal[3:]) / 0.02], -1)
    torch.testing.assert_close(td["observation"][:, :7], expected)
    torch.testing.assert_close(td["observation"][:, 7], td["phase"][:, 0])
    for bad in ("[0.01,0.01]", "[0.01,0,0.01]"):
        with pytest.raises(ValueError, match=r"^residual\.obs_position_scale:"):
            validate_config(_cfg("env=toy", f"residual.obs_position_scale={bad}"))
    with pytest.raises(ValueError, match=r"^residual\.obs_position_scale:"):  # one number for 3 axes
        validate_config({"residual": {"obs_position_scale": 0.01}})


if __name__ == "__main__":
    pytest.main([__file__, "-q"])
