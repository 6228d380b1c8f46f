"""Scripted reference residuals: the feedback law's values and the CLI on the toy env."""

from __future__ import annotations

import json
import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_residual.diagnostics.scripted import constant_residual, feedback_residual, main
from torchrl_residual.geometry import axis_angle_to_quat


def _toy_env():
    from test_training import _toy_env as make

    overrides = ("adaptation=always", "agent=sac", "residual.max_delta_pos=0.01")
    overrides += ("residual.max_delta_rot=0.1",)
    return make(*overrides)[1]


def test_feedback_residual_is_the_proportional_law_on_the_goal_error():
    env = _toy_env()  # goal: identity pose at the origin; observation = (ee_pose - goal) / 0.01
    policy = feedback_residual(env, gains=(2.0, 0.5))
    q = axis_angle_to_quat(torch.tensor([0.0, 0.0, 0.04]))  # 0.04 rad about z
    pose = torch.cat([torch.tensor([0.002, -0.001, 0.004]), q])
    observation = torch.cat([(pose - torch.tensor([0, 0, 0, 1.0, 0, 0, 0])) / 0.01, torch.tensor([0.5])])
    action = policy(TensorDict({"observation": observation}, []))["action"]
    expected_pos = -2.0 * torch.tensor([0.002, -0.001, 0.004]) / 0.01
    expected_rot = 0.5 * torch.tensor([0.0, 0.0, -0.04]) / 0.1  # rotate back towards the goal
    torch.testing.assert_close(action, torch.cat([expected_pos, expected_rot]), atol=1e-5, rtol=1e-4)
    far = observation.clone()
    far[0] = 5.0  # 5 cm off: clipped to the residual range
    assert policy(TensorDict({"observation": far}, []))["action"][0] == -1.0
    with pytest.raises(ValueError, match="gains"):
        feedback_residual(env, gains=(1.0,))


def test_constant_residual_validates_its_action():
    policy = constant_residual([0, 0, -0.5, 0, 0, 0])
    out = policy(TensorDict({"observation": torch.zeros(3, 8)}, [3]))["action"]
    assert out.shape == (3, 6) and bool((out[:, 2] == -0.5).all())
    with pytest.raises(ValueError, match="action"):
        constant_residual([0, 0, 2.0, 0, 0, 0])


def test_cli_evaluates_a_scripted_residual_on_the_training_env(capsys):
    out = main(["--policy", "feedback", "--episodes", "2", "env=toy", "adaptation=always"])
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed == out and out["episodes"] == 2
    assert 0.0 <= out["eval/success_rate"] <= 1.0 and math.isfinite(out["eval/return"])


def test_failure_modes_split_unsuccessful_episodes_by_the_final_height():
    from torchrl_residual.diagnostics import failure_modes

    pose = lambda z: [0.001, -0.002, z, 1.0, 0.0, 0.0, 0.0]  # noqa: E731
    episodes = [
        {"success": 1.0, "final_interest_pose": pose(0.002)},
        {"success": 0.0, "final_interest_pose": pose(0.071)},  # on the wall top (two 3.5 cm cubes)
        {"success": 0.0, "final_interest_pose": pose(0.015)},  # jammed inside the pocket
        {"success": 0.0, "final_interest_pose": pose(0.053)},  # just above 1.5 cubes: rim
        {"success": 0.0},  # no pose (the toy env): not counted
    ]
    assert failure_modes(episodes) == {"success": 1, "rim": 2, "stall": 1}
    assert failure_modes(episodes, cube_size=0.05) == {"success": 1, "rim": 0, "stall": 3}  # threshold 75 mm


def test_step_response_of_the_toy_is_its_first_order_lag(capsys):
    from torchrl_residual.diagnostics.step_response import main as step_main

    # the toy closes half of its pose error per step: 1 - 0.5^k of a set-point step after k steps
    out = step_main(["--lead", "3", "--t0", "4", "--starts", "1", "env=toy", "env.config.goal_tolerance=0"])
    assert out["response"] == pytest.approx([0.875] * 6, abs=2e-3)
    assert [row[0] for row in out["curve"][:5]] == pytest.approx([0.0, 0.5, 0.75, 0.875, 0.9375], abs=2e-3)
    assert len(out["curve"]) == 16  # cut at the toy's 20-step episodes
    with pytest.raises(SystemExit):
        step_main(["--lead", "30", "--t0", "4", "--starts", "1", "env=toy"])
    assert "--lead" in capsys.readouterr().err
