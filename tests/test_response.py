"""Tests of the response estimate: it recovers a known first-order response on the toy env, picks the lead
past the dead time, and fills an axis that never moved."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from torchrl_residual.geometry import axis_angle_to_quat, quat_multiply
from torchrl_residual.testing import PoseLagEnv
from torchrl_residual.training.config import TargetConfig
from torchrl_residual.training.directional import DirectionalTargets
from torchrl_residual.training.response import (
    HORIZON,
    MIN_ROWS,
    estimate_response,
    response_lead,
    response_statistics,
)


class _Probe:
    """Set-points held for 3 steps, each a random move of the last (positions, and rotations if asked)."""

    def __init__(self, generator: torch.Generator, rotate: bool = True):
        self.generator, self.rotate, self.hold = generator, rotate, None

    def __call__(self, td):
        t = int(td["step_count"])
        if t == 0:
            self.hold = td["ee_pose"].clone()
        if t % 3 == 0:
            move = 0.01 * torch.randn(6, generator=self.generator)
            quat = self.hold[3:]
            if self.rotate:
                quat = quat_multiply(axis_angle_to_quat(move[3:]), quat)
            self.hold = torch.cat([self.hold[:3] + move[:3], quat])
        td["action"] = self.hold.clone()
        return td


def _episodes(n: int, lag: float = 0.3, rotate: bool = True, beta: float = 1.0) -> list:
    env = PoseLagEnv(horizon=30, lag=lag, seed=0)
    probe = _Probe(torch.Generator().manual_seed(0), rotate)
    out = []
    for _ in range(n):
        episode = env.rollout(30, probe)
        episode["next", "env_action"] = episode["action"]  # what the env received: here the action itself
        episode["beta"] = torch.full((30, 1), beta)
        out.append(episode)
    return out


def test_it_recovers_a_first_order_response():
    curve = estimate_response([response_statistics(e) for e in _episodes(10, lag=0.3)])
    d = torch.arange(1, HORIZON + 1, dtype=torch.float32)[:, None]  # [K, 1]
    expected = (1 - 0.7**d).expand(HORIZON, 6)  # p <- p + lag (p_des - p), q <- slerp(q, q_des, lag)
    torch.testing.assert_close(curve, expected, atol=2e-3, rtol=0)
    # past the dead time (none here) where the rise is half done: 1 - 0.7^2 = 0.51
    assert response_lead(curve) == 2


def test_an_axis_that_never_moved_takes_the_others_response():
    curve = estimate_response([response_statistics(e) for e in _episodes(10, rotate=False)])
    torch.testing.assert_close(curve[:, 3:], curve[:, :3].mean(-1, keepdim=True).expand(HORIZON, 3))


def test_no_estimate_before_enough_gated_steps():
    episodes = _episodes(10)
    few = [response_statistics(e) for e in episodes[: MIN_ROWS // 30]]
    assert estimate_response(few) is None
    closed = [response_statistics(e) for e in _episodes(10, beta=0.0)]  # the gate never opened
    assert estimate_response(closed) is None


def _targets(cfg: TargetConfig) -> DirectionalTargets:
    goal = torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    return DirectionalTargets(cfg, torch.tensor([0.01] * 3 + [0.1] * 3), goal, goal)


def _collected(episodes):
    data = torch.cat(episodes)
    for key in ("alpha",):
        data[key] = torch.ones(data.shape[0], 1)
    data["nominal_pose"] = data["ee_pose"]
    data["next", "nominal_pose"] = data["next", "ee_pose"]
    data["observation"] = data["ee_pose"]
    return data


def test_directional_targets_estimate_the_response_and_the_lead():
    estimate = {"interest_offset": "none", "lead": "estimate", "response": "estimate"}
    targets = _targets(TargetConfig(**estimate))
    episodes = _episodes(10, lag=0.3)
    targets.add(_collected(episodes[:2]))
    assert not targets.ready and len(targets) == 0  # 60 gated steps: no fit, no targets yet
    targets.add(_collected(episodes[2:]))
    assert targets.ready and targets.lead == 2 and len(targets) > 0
    torch.testing.assert_close(targets.response, torch.full((6,), 0.51), atol=2e-3, rtol=0)
    torch.testing.assert_close(targets.gain, torch.full((6,), 1 / 0.51), atol=1e-2, rtol=0)
    metrics = targets.metrics()
    assert metrics["lead"] == 2.0 and metrics["response_x"] == pytest.approx(0.51, abs=2e-3)
    restored = _targets(TargetConfig(**estimate))
    restored.load_state_dict(targets.state_dict())
    assert restored.lead == 2 and torch.equal(restored.response, targets.response)
    assert len(restored) == len(targets)


def test_fixed_numbers_are_used_as_given_and_the_gain_is_capped():
    targets = _targets(TargetConfig(interest_offset="none", lead=5, response=[0.5, 0.5, 0.5, 0.01, 0.2, 0.2]))
    assert targets.ready and targets.lead == 5 and not targets.estimate_response
    torch.testing.assert_close(targets.gain, torch.tensor([2.0, 2.0, 2.0, 10.0, 5.0, 5.0]))
    assert TargetConfig(response=[0.5] * 5).check()[0][0] == "response"
    assert TargetConfig(lead=-1).check()[0][0] == "lead"
    assert TargetConfig().check() == [] and TargetConfig(response="estimate", lead="estimate").check() == []


def test_the_default_learner_estimates_the_toys_response_and_inserts(tmp_path):
    """The default learner with ``response`` and ``lead`` estimated fits the toy's first-order response
    (half the pose error closed per step: r(d) = 1 - 0.5^d) and learns the toy's tracking bias with it."""
    from hydra import compose, initialize_config_dir

    from torchrl_residual.training import train

    conf = str(Path(__file__).resolve().parents[1] / "conf")
    overrides = ["env=toy", "+env.config.bias=[0.004,-0.004,0.0]", "env.config.goal_tolerance=0.003",
                 "logger=none", "progress=false", "residual.nominal_steps=15", "adaptation=always",
                 "eval.episodes=5", "eval.every_frames=100", "checkpoint.every_frames=0",
                 "total_frames=400", "agent.target.response=estimate",
                 "agent.target.lead=estimate"]  # fmt: skip
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        summary = train(compose("config", overrides=overrides), tmp_path)
    assert summary["agent"] == "sac_directional"
    lead = summary["train/lead"]  # r(1) = 0.5 is half the settled response: the rule's edge, 1 or 2
    assert lead in (1.0, 2.0)
    for axis in ("x", "y", "z"):
        assert summary[f"train/response_{axis}"] == pytest.approx(1 - 0.5**lead, abs=0.02)
    assert summary["eval/success_rate"] >= 0.8


def test_any_pose_env_rollout_gives_the_response():
    """The estimate reads only a pose and the set-point sent: a plain PoseLagEnv rollout, its ``action`` the
    set-point and no gate, gives the same first-order response."""
    env = PoseLagEnv(horizon=30, lag=0.4, seed=1)
    probe = _Probe(torch.Generator().manual_seed(1))
    rollouts = [env.rollout(30, probe) for _ in range(8)]
    stats = [response_statistics(r, setpoint_key="action", beta_key=None) for r in rollouts]
    curve = estimate_response(stats)
    d = torch.arange(1, HORIZON + 1, dtype=torch.float32)[:, None]
    torch.testing.assert_close(curve, (1 - 0.6**d).expand(HORIZON, 6), atol=2e-3, rtol=0)
