"""make_residual_env's defaults on envs that are not the Panda, the reset-mask helper, argument errors."""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import PendulumEnv
from torchrl.envs.utils import check_env_specs
from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv

from torchrl_residual.testing import PoseLagEnv
from torchrl_residual.transforms import (
    AlwaysOnGate,
    DelayedGate,
    DistanceGate,
    NominalPolicy,
    PoseComposition,
    ProMPNominal,
    ResidualAction,
    TimeGate,
    VarianceGate,
    default_policy_obs_keys,
    make_residual_env,
)
from torchrl_residual.transforms._base import reset_mask
from torchrl_residual.transforms.composition import gated_slerp


class _Hold(torch.nn.Module):
    def forward(self, pose):
        return pose.clone()


def _hold(in_key="ee_pose", out_key="nominal_pose"):
    return NominalPolicy(TensorDictModule(_Hold(), [in_key], [out_key]), out_key=out_key)


def test_default_observation_is_the_envs_own():
    """Without policy_obs_keys the agent sees the base env's float vectors (not a Panda key)."""
    env = make_residual_env(PoseLagEnv(batch_size=(2,)), _hold(), AlwaysOnGate(), PoseComposition(0.01, 0.1))
    assert default_policy_obs_keys(PoseLagEnv()) == ["ee_pose", "interest_pose"]  # step_count is int64
    check_env_specs(env)
    td = env.reset()
    torch.testing.assert_close(td["observation"], torch.cat([td["ee_pose"], td["interest_pose"]], -1))
    paper = make_residual_env(
        PoseLagEnv(), _hold(), AlwaysOnGate(), PoseComposition(0.01, 0.1), policy_obs_keys=("ee_pose",)
    )
    assert paper.observation_spec["observation"].shape == (7,)


def test_default_observation_on_a_torchrl_mock_env():
    """TorchRL's mock env: its own observation (and observation_orig) reach the agent."""
    base = ContinuousActionVecMockEnv()
    assert default_policy_obs_keys(base) == ["observation", "observation_orig"]
    env = make_residual_env(
        base, _hold("observation", "nominal_action"), None, ResidualAction(alpha_key=None, beta_key=None)
    )
    check_env_specs(env)
    td = env.reset()
    assert td["observation"].shape == (14,)
    torch.testing.assert_close(td["observation"][7:], td["observation_orig"])


def test_no_default_without_vector_observations():
    """PendulumEnv's observations are scalars and a nested params group: nothing to default to."""
    assert default_policy_obs_keys(PendulumEnv()) == []
    nominal = NominalPolicy(TensorDictModule(lambda th: th.unsqueeze(-1), ["th"], ["nominal_action"]))
    with pytest.raises(ValueError, match="policy_obs_keys.*pass policy_obs_keys"):
        make_residual_env(PendulumEnv(), nominal, None, ResidualAction(alpha_key=None, beta_key=None))
    with pytest.raises(ValueError, match="policy_obs_keys: expected at least one key"):
        make_residual_env(
            PoseLagEnv(), _hold(), AlwaysOnGate(), PoseComposition(0.01, 0.1), policy_obs_keys=()
        )
    with pytest.raises(ValueError, match=r"\['pose'\] are not observations"):
        make_residual_env(
            PoseLagEnv(), _hold(), AlwaysOnGate(), PoseComposition(0.01, 0.1), policy_obs_keys=["pose"]
        )


def test_reset_mask_reads_the_reset_entry():
    """The one place the private ``"_reset"`` entry is read: all rows without it, its rows with it."""
    assert reset_mask(None, torch.Size([3])).tolist() == [True, True, True]
    td = TensorDict({"_reset": torch.tensor([[True], [False], [True]])}, batch_size=[3])
    assert reset_mask(td, td.batch_size).tolist() == [True, False, True]
    assert reset_mask(TensorDict(batch_size=[2]), torch.Size([2])).tolist() == [True, True]
    assert bool(reset_mask(TensorDict({"_reset": torch.tensor([False])}), torch.Size([]))) is False


def test_reset_mask_in_a_partial_reset():
    """TorchRL writes ``"_reset"`` for a partial reset of a batched env: only those rows are conditioned."""
    from torchrl_residual.testing import synthetic_promp

    promp, orientation = synthetic_promp()
    env = make_residual_env(
        PoseLagEnv(batch_size=(2,), horizon=(2, 4)),
        ProMPNominal(promp, orientation, nominal_steps=5),
        VarianceGate(0.03),
        PoseComposition(0.01, 0.1),
        policy_obs_keys=("ee_pose",),
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the synthetic ProMP's start region is not the toy env's
        rollout = env.rollout(3, break_when_any_done=False)
    w = rollout["nominal_weights"]
    assert torch.equal(w[1, 0], w[1, 2]) and not torch.equal(w[0, 0], w[0, 2])  # env 0 reset at step 2


def test_removed_integrator_argument():
    with pytest.raises(TypeError, match="integrator"):
        make_residual_env(PoseLagEnv(), _hold(), AlwaysOnGate(), PoseComposition(0.01, 0.1), integrator=None)


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: VarianceGate(0), "eps: expected > 0, got 0"),
        (lambda: DistanceGate(-0.1), "threshold: expected > 0 (metres), got -0.1"),
        (
            lambda: DistanceGate(0.1, goal=(0.0, 0.0)),
            "goal: expected a position of 3 numbers, got (0.0, 0.0)",
        ),
        (lambda: TimeGate(0), "settling_steps: expected > 0, got 0"),
        (lambda: DelayedGate(-1), "start_step: expected >= 0, got -1"),
        (
            lambda: PoseComposition(0.0, 0.1),
            "max_delta_pos: expected a positive number or 3 positive numbers, got 0.0",
        ),
        (lambda: ResidualAction(scale=0.0), "scale: expected > 0, got 0.0"),
    ],
)
def test_argument_errors_start_with_the_argument(make, message):
    """``<argument>: expected ..., got ...``, so a config loader can prefix the config path."""
    with pytest.raises(ValueError) as info:
        make()
    assert str(info.value) == message


def test_gated_slerp_matches_the_slerp_it_skips():
    """Without a fractional alpha the slerp is not computed: the result is the plain formula's."""
    from torchrl_residual.geometry import quat_normalize, quat_slerp

    gen = torch.Generator().manual_seed(0)
    c, n = quat_normalize(torch.randn(8, 4, generator=gen)), quat_normalize(torch.randn(8, 4, generator=gen))
    for alpha in (torch.tensor([0.0, 1.0] * 4), torch.tensor([-0.5, 1.5, 0.0, 1.0, 0.3, 0.0, 1.0, 0.9])):
        alpha = alpha.unsqueeze(-1)
        clamped = alpha.clamp(0.0, 1.0)
        inside = (alpha > 0) & (alpha < 1)
        plain = torch.where(inside, quat_slerp(c, n, clamped), torch.where(alpha >= 1, n, c))
        assert torch.equal(gated_slerp(c, n, alpha), plain)


if __name__ == "__main__":
    pytest.main([__file__, "-q"])
