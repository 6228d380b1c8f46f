"""IntegratedResidual: the agent's action moves a held residual (exact values, specs, resets)."""

from __future__ import annotations

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import SerialEnv
from torchrl.envs.utils import check_env_specs

from torchrl_residual.testing import PoseLagEnv
from torchrl_residual.transforms import (
    AlwaysOnGate,
    DelayedGate,
    IntegratedResidual,
    NominalPolicy,
    PoseComposition,
    make_residual_env,
)


class _HoldPose(torch.nn.Module):
    def forward(self, pose):
        return pose.clone()


def _env(gate, batch=(2,), horizon=6, rate=0.25):
    module = TensorDictModule(_HoldPose(), ["ee_pose"], ["nominal_pose"])
    nominal = NominalPolicy(module, out_key="nominal_pose")
    base = PoseLagEnv(batch_size=batch, horizon=horizon)
    composition = PoseComposition(0.01, 0.1)
    return make_residual_env(base, nominal, gate, composition, integrator=IntegratedResidual(rate))


def test_the_held_residual_integrates_the_rate_and_clips():
    env = _env(AlwaysOnGate())
    td = env.reset()
    assert torch.equal(td["residual_state"], torch.zeros(2, 6))
    held = []
    for _ in range(5):
        # 2.0 is clipped to 1
        td["action"] = torch.tensor([[1.0, -1.0, 0.5, 0, 0, 0], [2.0, 0, 0, 0, 0, -0.2]])
        out = env.step(td)
        held.append(out["next", "residual_state"])
        prev, td = td, out["next"].clone()
    held = torch.stack(held)  # [T, B, 6]
    torch.testing.assert_close(held[:, 0, 0], torch.tensor([0.25, 0.5, 0.75, 1.0, 1.0]))  # clipped at 1
    torch.testing.assert_close(held[:, 0, 2], torch.tensor([0.125, 0.25, 0.375, 0.5, 0.625]))
    torch.testing.assert_close(held[:, 1, 5], -0.05 * torch.arange(1, 6.0))
    # the composition received the held residual: env action = nominal (held pose) + r_{t+1} * 1 cm
    expected = prev["nominal_pose"][:, :3] + held[-1][:, :3] * 0.01
    torch.testing.assert_close(out["next", "env_action"][:, :3], expected)


def test_the_residual_is_held_at_zero_while_the_gate_is_closed():
    env = _env(DelayedGate(3), batch=(1,))
    td = env.reset()
    states = []
    for _ in range(5):
        td["action"] = torch.ones(1, 6)
        out = env.step(td)
        states.append(float(out["next", "residual_state"][0, 0]))
        td = out["next"].clone()
    assert states == [0.0, 0.0, 0.0, 0.25, 0.5]  # beta = 0 before step 3


def test_specs_batched_envs_and_partial_resets():
    env = _env(AlwaysOnGate(), batch=(3,))
    check_env_specs(env)
    assert env.observation_spec["observation"].shape == (3, 13)  # ee_pose (7) + residual_state (6)
    serial = SerialEnv(2, lambda: _env(AlwaysOnGate(), batch=(), horizon=4))
    check_env_specs(serial)
    rollout = serial.rollout(9, break_when_any_done=False)
    steps = rollout["step_count"].squeeze(-1)  # [2, T]; resets after 4 steps
    state = rollout["residual_state"]
    assert torch.equal(state[steps == 0], torch.zeros_like(state[steps == 0]))  # zero at every episode start
    with pytest.raises(ValueError, match="rate"):
        IntegratedResidual(0.0)


def test_pose_delta_is_the_last_steps_motion():
    from torchrl.envs import TransformedEnv

    from torchrl_residual.geometry import quat_difference
    from torchrl_residual.transforms import PoseDelta

    env = TransformedEnv(PoseLagEnv(batch_size=(2,), horizon=5), PoseDelta("ee_pose", "pose_delta"))
    check_env_specs(env)
    rollout = env.rollout(4)
    assert torch.equal(rollout["pose_delta"][:, 0], torch.zeros(2, 6))  # 0 at reset
    before, after = rollout["ee_pose"], rollout["next", "ee_pose"]
    rotation = quat_difference(after[..., 3:], before[..., 3:])
    expected = torch.cat([after[..., :3] - before[..., :3], rotation], -1)
    torch.testing.assert_close(rollout["next", "pose_delta"], expected)
    assert rollout["next", "pose_delta"].abs().sum() > 0
