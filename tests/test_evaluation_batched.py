"""The batched evaluation (a SerialEnv of Ubongo envs under the transforms) against the sequential one."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict.nn import TensorDictModule

from torchrl_residual.envs import make_env
from torchrl_residual.training import validate_config
from torchrl_residual.training.envs import fit_nominal, make_training_env
from torchrl_residual.training.evaluation import evaluate, zero_residual_policy

CONF = str(Path(__file__).resolve().parents[1] / "conf")


def _cfg(*overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return validate_config(compose("config", overrides=["logger=none", *overrides]))


class _Lateral(torch.nn.Module):
    """A feedback residual on the observation, batch-invariant: a row's output does not depend on others."""

    def forward(self, observation):
        action = torch.zeros(*observation.shape[:-1], 6)
        action[..., :2] = (-0.3 * observation[..., :2]).clamp(-1.0, 1.0)
        return action


@pytest.mark.parametrize("gains", ["high", "low"])
def test_batched_evaluation_equals_sequential_episode_by_episode(gains):
    cfg = _cfg(f"env.config.gains={gains}")
    nominal = fit_nominal(cfg)
    sequential = make_training_env(cfg, nominal, seed=cfg.eval.seed)
    batched = make_training_env(cfg, nominal, seed=cfg.eval.seed, batch=2)  # rounds of 2, 2 and 1
    policy = TensorDictModule(_Lateral(), in_keys=["observation"], out_keys=["action"])
    try:
        a = evaluate(sequential, policy, 5, cfg.eval.seed)
        b = evaluate(batched, policy, 5, cfg.eval.seed)
        again = evaluate(batched, policy, 5, cfg.eval.seed)  # re-seeded: the same starts every call
    finally:
        sequential.close(raise_if_closed=False)
        batched.close(raise_if_closed=False)
    assert len(b["episodes"]) == 5
    if gains == "high":  # stiff: the nominal inserts, so success and steps are tested, not only failures
        assert a["eval/success_rate"] >= 0.5
    for x, y, z in zip(a["episodes"], b["episodes"], again["episodes"]):
        assert (y["success"], y["steps_to_success"], y["gate_open_step"]) == (
            x["success"], x["steps_to_success"], x["gate_open_step"]
        )  # fmt: skip
        # the transforms' float32 arithmetic over a batch rounds differently from one row (1 ulp), which
        # contact can grow to micrometres within an episode
        assert y["return"] == pytest.approx(x["return"], rel=1e-3)
        assert y["final_interest_pose"] == pytest.approx(x["final_interest_pose"], abs=1e-4)
        assert z == y
    assert b["eval/success_rate"] == a["eval/success_rate"]
    assert b["eval/steps_to_success"] == a["eval/steps_to_success"]


def test_seek_episode_starts_where_the_sequence_would():
    env = make_env(seed=0)
    env.set_seed(5)
    starts = [env.reset()["interest_pose"] for _ in range(4)]
    for k in (0, 3, 1):
        env.seek_episode(5, k)
        assert torch.equal(env.reset()["interest_pose"], starts[k])
        assert env.reset_draws == 1
    with pytest.raises(ValueError, match="episode"):
        env.seek_episode(5, -1)


def test_batched_env_is_refused_off_ubongo():
    cfg = _cfg("env=toy")
    with pytest.raises(ValueError, match="batch: a batched residual env needs env=ubongo"):
        make_training_env(cfg, fit_nominal(cfg), seed=0, batch=2)


def test_evaluate_refuses_a_batched_env_without_seekable_starts():
    from torchrl_residual.testing import PoseLagEnv

    env = PoseLagEnv(batch_size=[2])
    with pytest.raises(ValueError, match="seek_episode"):
        evaluate(env, zero_residual_policy(env), 2, 0)
