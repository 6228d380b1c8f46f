"""ProMPNominal (paper Sec. III-D) and NominalPolicy: values against the ProMP API, partial resets, specs."""

from __future__ import annotations

import copy
import functools
import warnings

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from torchrl_residual.geometry import pose_compose
from torchrl_residual.promp import ProMP
from torchrl_residual.testing import PoseLagEnv, synthetic_demos, synthetic_promp
from torchrl_residual.transforms import (
    NominalPolicy,
    PoseComposition,
    ProMPNominal,
    VarianceGate,
    chi2_quantile,
    make_residual_env,
)

PROMP, ORIENTATION = synthetic_promp()
GRASP = torch.tensor([0.0, 0.0, 0.1, 0.0, 1.0, 0.0, 0.0])  # TCP 10 cm above, flipped about x
STEPS = 10


def make_env(horizon=(3, 5, 7), batch=(3,), grasp=GRASP, include_phase=True):
    nominal = ProMPNominal(PROMP, ORIENTATION, grasp=grasp, nominal_steps=STEPS)
    env = PoseLagEnv(batch_size=batch, horizon=horizon, grasp=grasp)
    return make_residual_env(
        env,
        nominal,
        VarianceGate(0.01),
        PoseComposition(0.01, 0.1),
        policy_obs_keys=("ee_pose",),
        include_phase=include_phase,
    )


def _expected(weights_start, step_count, grasp=GRASP):
    """The nominal from the ProMP API: condition, mean at the env's phase, orientation, grasp."""
    conditioned = PROMP.condition(0.0, weights_start.double(), 1e-6 * torch.eye(3, dtype=torch.float64))
    z = (step_count.double() / STEPS).clamp(0, 1)  # [M, 1]
    pos = conditioned.mean(z)[..., 0, :]  # [M, 3]
    interest = torch.cat([pos, ORIENTATION.orientation(z.squeeze(-1))], -1)
    return pose_compose(interest, grasp.double()).float(), PROMP.std(z.squeeze(-1)).float()


def test_chi2_quantile():
    assert chi2_quantile(0.99, 3) == pytest.approx(11.3449, abs=1e-4)
    assert chi2_quantile(0.95, 1) == pytest.approx(3.8415, abs=1e-4)


def test_nominal_values_and_partial_resets():
    env = make_env()
    check_env_specs(env)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rollout = env.rollout(12, break_when_any_done=False)  # [3, 12]
    steps = rollout["step_count"]  # [3, 12, 1]
    # phase z = clamp(t / T, 0, 1) at each env's own step
    torch.testing.assert_close(rollout["phase"], (steps.float() / STEPS).clamp(0, 1))
    # the start (step 0) of each episode: conditioned on that env's interest position
    starts = rollout["interest_pose"][..., :3]
    episode_start = torch.cummax(
        torch.where(steps.squeeze(-1) == 0, torch.arange(12), 0), dim=1
    ).values  # [3, 12]
    start_pos = torch.gather(starts, 1, episode_start.unsqueeze(-1).expand(-1, -1, 3))  # [3, 12, 3]
    pose, std = _expected(start_pos.reshape(-1, 3), steps.reshape(-1, 1))
    torch.testing.assert_close(rollout["nominal_pose"].reshape(-1, 7), pose, atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(rollout["nominal_std"].reshape(-1, 3), std)
    # at z = 0 the conditioned mean is the observed start (cond_std = 1 mm, tight ProMP start)
    first = rollout["nominal_pose"][:, 0]
    torch.testing.assert_close(pose_compose(first, _inv(GRASP))[:, :3], starts[:, 0], atol=2e-3, rtol=0)
    # per-env state: the weights change exactly at that env's resets, never elsewhere
    w = rollout["nominal_weights"]
    changed = (w[:, 1:] != w[:, :-1]).any(-1)  # [3, 11]
    torch.testing.assert_close(changed, steps[:, 1:, 0] == 0)
    assert rollout["observation"].shape == (3, 12, 8)  # ee_pose + phase


def _inv(pose):
    from torchrl_residual.geometry import pose_invert

    return pose_invert(pose)


def test_unbatched_and_batched_evaluation_agree():
    """An unbatched env reads its phase index as a number (one matrix-vector product); a batch gathers one
    table row per env. Both give the ProMP API's values, steps outside [0, T] clamped to the ends."""
    nominal = ProMPNominal(PROMP, ORIENTATION, grasp=GRASP, nominal_steps=STEPS)
    starts = torch.tensor([[0.0, 0.0, 0.07], [0.03, -0.02, 0.09], [-0.04, 0.01, 0.06], [0.01, 0.04, 0.08]])
    weights = nominal.condition(starts)  # [4, D*N]
    steps = torch.tensor([[-2], [0], [4], [STEPS + 5]])
    batched = nominal.nominal(weights, steps)
    pose, std = _expected(starts, steps.clamp(0, STEPS))
    torch.testing.assert_close(batched["nominal_pose"], pose, atol=2e-5, rtol=1e-4)
    torch.testing.assert_close(batched["nominal_std"], std)
    for i in range(4):
        single = nominal.nominal(weights[i], steps[i])
        for key, value in single.items():
            assert value.shape == batched[key].shape[1:]
            torch.testing.assert_close(value, batched[key][i], atol=1e-6, rtol=0)
    assert nominal.nominal(weights[1], steps[1])["phase"].item() == 0.0
    assert nominal.nominal(weights[3], steps[3])["phase"].item() == 1.0


def test_grasp_none_is_the_interest_pose():
    env = make_env(horizon=4, batch=(2,), grasp=None)
    td = env.reset()
    pose, _ = _expected(
        td["interest_pose"][:, :3], td["step_count"], grasp=torch.tensor([0.0, 0, 0, 1, 0, 0, 0])
    )
    torch.testing.assert_close(td["nominal_pose"], pose, atol=2e-5, rtol=1e-4)


def test_start_distribution_and_warning_once():
    nominal = ProMPNominal(PROMP, ORIENTATION, nominal_steps=STEPS)
    mean0 = PROMP.mean(torch.zeros(1))[0].float()
    cov0 = PROMP.cov(torch.zeros(1))[0]
    r = torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]], dtype=torch.float64)
    expected = (r @ torch.linalg.inv(cov0) * r).sum(-1).sqrt().float().unsqueeze(-1)
    torch.testing.assert_close(nominal.start_distance(mean0 + r.float()), expected, rtol=1e-4, atol=1e-4)
    far = PoseLagEnv(batch_size=(2,), start_low=(0.4, 0.4, 0.4), start_high=(0.41, 0.41, 0.41))
    promp = copy.deepcopy(PROMP)  # a ProMP that has not warned yet in this process
    nominal = ProMPNominal(promp, ORIENTATION, nominal_steps=STEPS)
    env = make_residual_env(far, nominal, VarianceGate(0.01), PoseComposition(0.01, 0.1))
    with pytest.warns(UserWarning, match="outside the demonstrations") as record:
        td = env.reset()
    assert record[0].filename == __file__  # attributed to the caller, not to TorchRL
    assert not td["start_in_distribution"].any() and (td["start_mahalanobis"] ** 2 > 11.34).all()
    # once per ProMP: again, and from a second env on the same ProMP (a run's eval env), nothing
    other = make_residual_env(
        PoseLagEnv(batch_size=(2,), start_low=(0.4, 0.4, 0.4), start_high=(0.41, 0.41, 0.41)),
        ProMPNominal(promp, ORIENTATION, nominal_steps=STEPS),
        VarianceGate(0.01),
        PoseComposition(0.01, 0.1),
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env.reset()
        other.reset()
    near = PoseLagEnv(batch_size=(2,), start_low=tuple(mean0.tolist()), start_high=tuple(mean0.tolist()))
    env = make_residual_env(
        near,
        ProMPNominal(PROMP, ORIENTATION, nominal_steps=STEPS),
        None,
        PoseComposition(0.01, 0.1, alpha_key=None, beta_key=None),
    )
    td = env.reset()
    assert td["start_in_distribution"].all() and td["start_mahalanobis"].max() < 1e-3


def test_bad_input():
    with pytest.raises(ValueError, match="grasp"):
        ProMPNominal(PROMP, ORIENTATION, grasp=torch.tensor([0.0, 0, 0, 2, 0, 0, 0]))
    with pytest.raises(ValueError, match="unbatched"):
        ProMPNominal(PROMP.condition(0.0, torch.zeros(2, 3), 1e-6), ORIENTATION)
    with pytest.raises(ValueError, match="nominal_steps"):
        ProMPNominal(PROMP, ORIENTATION, nominal_steps=0)
    planar = ProMP.fit([p[:, :2] for p in synthetic_demos()[0]], num_basis=8)  # a 2-D position
    with pytest.raises(ValueError, match="D >= 3"):
        ProMPNominal(planar, ORIENTATION)
    nominal = ProMPNominal(PROMP, ORIENTATION, interest_key="ee_position")
    with pytest.raises(ValueError, match="'ee_position'"):
        make_residual_env(PoseLagEnv(), nominal, VarianceGate(0.01), PoseComposition(0.01, 0.1))


def test_serial_and_parallel_partial_resets():
    fns = [functools.partial(make_env, 4, ()), functools.partial(make_env, 7, ())]
    for env in (SerialEnv(2, fns), ParallelEnv(2, fns, mp_start_method="fork")):
        try:
            check_env_specs(env)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                rollout = env.rollout(10, break_when_any_done=False)
            steps = rollout["step_count"].squeeze(-1)
            assert steps[0].tolist() == [0, 1, 2, 3, 0, 1, 2, 3, 0, 1]
            assert steps[1].tolist() == [0, 1, 2, 3, 4, 5, 6, 0, 1, 2]
            torch.testing.assert_close(rollout["phase"].squeeze(-1), steps.float() / STEPS)
            w = rollout["nominal_weights"]
            torch.testing.assert_close((w[:, 1:] != w[:, :-1]).any(-1), steps[:, 1:] == 0)
        finally:
            env.close(raise_if_closed=False)


class _PD(torch.nn.Module):
    def forward(self, ee_pose):
        return -2.0 * ee_pose[..., :3]


def test_nominal_policy_infers_spec():
    nominal = NominalPolicy(TensorDictModule(_PD(), ["ee_pose"], ["nominal_action"]))
    from torchrl.envs import TransformedEnv

    env = TransformedEnv(PoseLagEnv(batch_size=(2,)), nominal)
    spec = env.observation_spec["nominal_action"]
    assert spec.shape == (2, 3) and spec.dtype == torch.float32
    td = env.reset()
    torch.testing.assert_close(td["nominal_action"], -2.0 * td["ee_pose"][:, :3])
    with pytest.raises(ValueError, match="out_key"):
        NominalPolicy(TensorDictModule(_PD(), ["ee_pose"], ["u"]))


@pytest.mark.slow
def test_panda_env_check():
    """The full stack on the Panda env of ``torchrl_residual.envs`` (slow: it builds the MuJoCo model)."""
    from torchrl_residual.envs import make_env

    env = make_residual_env(
        make_env(seed=0),
        ProMPNominal(PROMP, ORIENTATION, nominal_steps=80),
        VarianceGate(0.01),
        PoseComposition(0.01, 0.1),
        policy_obs_keys=("ee_pose",),
        include_phase=True,
    )
    check_env_specs(env)
    assert env.action_spec.shape == (6,) and env.observation_spec["observation"].shape == (8,)


if __name__ == "__main__":
    pytest.main([__file__, "-q"])
