"""Replayed deviations of a deterministic residual (the ground truth of a critic's action dependence)."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_residual.diagnostics.deviations import (
    Deviation,
    critic_values,
    main,
    replay_deviations,
    return_to_go,
    summarize,
)
from torchrl_residual.diagnostics.scripted import constant_residual
from torchrl_residual.training import SACConfig, SACLearner

SPEC = Bounded(-1.0, 1.0, shape=(6,))


def _toy_env(*overrides):
    from test_training import _toy_env as make

    return make("adaptation=always", "residual.max_delta_pos=0.01", "residual.max_delta_rot=0.1", *overrides)[
        1
    ]


def test_deviation_moves_one_coordinate_at_one_step_or_from_it_on_and_clips():
    policy = Deviation(constant_residual([0.9, 0, 0, 0, 0, 0]))
    actions = {}
    for held in (False, True):
        policy.set(2, coord=0, delta=0.3, held=held)
        out = [
            policy(TensorDict({"observation": torch.zeros(8), "step_count": torch.tensor([t])}, []))[
                "action"
            ][0]
            for t in range(4)
        ]
        actions[held] = [round(float(a), 4) for a in out]
    assert actions[False] == [0.9, 0.9, 1.0, 0.9]  # only at step 2, clipped to the residual's box
    assert actions[True] == [0.9, 0.9, 1.0, 1.0]
    policy.set(None)
    assert float(
        policy(TensorDict({"observation": torch.zeros(8), "step_count": torch.tensor([2])}, []))["action"][0]
    ) == pytest.approx(0.9)


def test_return_to_go_discounts_from_the_step_on():
    rollout = TensorDict(
        {
            "step_count": torch.arange(4).unsqueeze(-1),
            ("next", "reward"): torch.tensor([[1.0], [2.0], [4.0], [8.0]]),
        },
        [4],
    )
    assert return_to_go(rollout, 2, 0.5) == pytest.approx(4.0 + 0.5 * 8.0)
    assert return_to_go(rollout, 0, 1.0) == pytest.approx(15.0)


def test_replay_is_exact_and_one_step_and_held_agree_at_the_last_step():
    env = _toy_env("env.config.goal_tolerance=1e-9")  # no early success: every episode runs to its horizon
    policy = constant_residual([0.0] * 6)
    env.set_seed(1000)
    last = env.rollout(100, policy, break_when_any_done=True).shape[0] - 1  # start 0's final step
    records = replay_deviations(env, policy, [0, 1], [3, last], seed=1000, gamma=0.99, delta=0.5)
    assert all(len(r["one"]) == 12 and len(r["held"]) == 12 for r in records)
    again = replay_deviations(env, policy, [0, 1], [3, last], seed=1000, gamma=0.99, delta=0.5, held=False)
    assert [r["return"] for r in again] == [r["return"] for r in records]  # the seeded env replays exactly
    assert [e["dG"] for e in again[0]["one"]] == [e["dG"] for e in records[0]["one"]]
    final = next(r for r in records if r["start"] == 0 and r["step"] == last)
    assert [e["dG"] for e in final["one"]] == [e["dG"] for e in final["held"]]  # nothing after the last step
    early = next(r for r in records if r["start"] == 0 and r["step"] == 3)
    assert any(abs(h["dG"] - o["dG"]) > 1e-6 for h, o in zip(early["held"], early["one"]))
    # the toy reward is the position error: every position deviation changes it, no rotation does
    assert all((e["dG"] != 0.0) == (e["coord"] < 3) for e in early["one"])
    summary = summarize(records)
    assert summary["states"] == len(records) and summary["one"]["n"] == 12 * len(records)
    assert summary["one"]["p90_abs"] >= summary["one"]["median_abs"] > 0
    with pytest.raises(ValueError, match="delta"):
        replay_deviations(env, policy, [0], [3], seed=1000, delta=0.0)
    env.close()


def test_critic_comparison_reads_every_q_network_and_reports_the_agreement():
    env = _toy_env()
    torch.manual_seed(0)
    agent = SACLearner(SACConfig(buffer_size=100), env.observation_spec["observation"].shape[-1], SPEC)
    obs, act = torch.randn(3, env.observation_spec["observation"].shape[-1]), torch.rand(3, 6) * 2 - 1
    q = critic_values(agent, obs, act)
    assert q.shape == (2, 3) and not torch.equal(q[0], q[1])  # two independently initialised critics
    records = replay_deviations(
        env,
        constant_residual([0.0] * 6),
        [0],
        [3, 5],
        seed=1000,
        held=False,
        critic=lambda o, a: critic_values(agent, o, a),
    )
    entry = records[0]["one"][0]
    base_obs = records[0]
    assert "dQ" in entry and "q" in base_obs
    critic = summarize(records)["critic"]
    assert set(critic) == {"q_over_return_median", "dQ", "correlation", "sign_agreement", "best_matches"}
    assert critic["best_matches"][1] == 2 and -1.0 <= critic["correlation"] <= 1.0
    env.close()


def test_cli_prints_the_summary(capsys):
    out = main(
        [
            "--policy",
            "feedback",
            "--starts",
            "1",
            "--steps",
            "3",
            "--held",
            "false",
            "env=toy",
            "adaptation=always",
        ]
    )
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed == out and out["states"] == 1 and out["one"]["n"] == 12 and "held" not in out
