"""PoseComposition and ResidualAction: exact maths, the paper's special cases, replay buffer, bad input."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_residual.geometry import (
    matrix_to_quat,
    quat_angle,
    quat_slerp,
    quat_to_matrix,
)
from torchrl_residual.testing import PoseLagEnv
from torchrl_residual.transforms import (
    AlwaysOnGate,
    NominalPolicy,
    PoseComposition,
    ResidualAction,
    TimeGate,
    make_residual_env,
)


def _random_pose(n, gen):
    q = torch.randn(n, 4, generator=gen)
    return torch.cat([0.1 * torch.randn(n, 3, generator=gen), q / q.norm(dim=-1, keepdim=True)], -1)


def _compose(comp, current, nominal, residual, alpha, beta):
    td = TensorDict(
        {"ee_pose": current, "nominal_pose": nominal, "action": residual, "alpha": alpha, "beta": beta},
        batch_size=residual.shape[:-1],
    )
    return comp.inv(td)["action"]


GEN = torch.Generator().manual_seed(0)
N = 16
CURRENT, NOMINAL = _random_pose(N, GEN), _random_pose(N, GEN)
RESIDUAL = 2 * torch.rand(N, 6, generator=GEN) - 1
ONE, ZERO = torch.ones(N, 1), torch.zeros(N, 1)


def _rodrigues(v):
    """Rotation matrix of an axis-angle vector, written independently of the quaternion code."""
    theta = v.norm(dim=-1, keepdim=True).unsqueeze(-1)  # [N, 1, 1]
    k = v / v.norm(dim=-1, keepdim=True)
    K = torch.zeros(*v.shape[:-1], 3, 3)
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K = K - K.mT
    return torch.eye(3) + torch.sin(theta) * K + (1 - torch.cos(theta)) * K @ K


def test_paper_formulas_at_alpha_beta_one():
    comp = PoseComposition(max_delta_pos=0.02, max_delta_rot=(0.1, 0.2, 0.3))
    out = _compose(comp, CURRENT, NOMINAL, RESIDUAL, ONE, ONE)
    dp = RESIDUAL[:, :3] * 0.02
    dnu = RESIDUAL[:, 3:] * torch.tensor([0.1, 0.2, 0.3])
    torch.testing.assert_close(out[:, :3], NOMINAL[:, :3] + dp)  # p_des = p_nom + dp
    # q_des = dq ∘ q_nom, checked with rotation matrices: R(q_des) = R(dnu) R(q_nom)
    torch.testing.assert_close(quat_to_matrix(out[:, 3:]), _rodrigues(dnu) @ quat_to_matrix(NOMINAL[:, 3:]))


def test_beta_zero_is_exactly_the_nominal():
    comp = PoseComposition(0.02, 0.1)
    out = _compose(comp, CURRENT, NOMINAL, RESIDUAL, ONE, ZERO)
    assert torch.equal(out, NOMINAL)


def test_alpha_zero_residual_acts_around_current_pose():
    comp = PoseComposition(0.02, 0.1)
    out = _compose(comp, CURRENT, NOMINAL, RESIDUAL, ZERO, ONE)
    torch.testing.assert_close(out[:, :3], CURRENT[:, :3] + 0.02 * RESIDUAL[:, :3])
    expected = _rodrigues(0.1 * RESIDUAL[:, 3:]) @ quat_to_matrix(CURRENT[:, 3:])
    torch.testing.assert_close(quat_to_matrix(out[:, 3:]), expected)
    # alpha = 0, beta = 0: hold the current pose exactly
    assert torch.equal(_compose(comp, CURRENT, NOMINAL, RESIDUAL, ZERO, ZERO), CURRENT)


def test_intermediate_gate_interpolates():
    comp = PoseComposition(0.02, 0.1)
    alpha, beta = torch.full((N, 1), 0.25), torch.full((N, 1), 0.5)
    out = _compose(comp, CURRENT, NOMINAL, RESIDUAL, alpha, beta)
    p = CURRENT[:, :3] + 0.25 * (NOMINAL[:, :3] - CURRENT[:, :3]) + 0.5 * 0.02 * RESIDUAL[:, :3]
    torch.testing.assert_close(out[:, :3], p)
    q_mid = quat_slerp(CURRENT[:, 3:], NOMINAL[:, 3:], 0.25)
    # the slerp point is a quarter of the way along the geodesic
    torch.testing.assert_close(
        quat_angle(CURRENT[:, 3:], q_mid), 0.25 * quat_angle(CURRENT[:, 3:], NOMINAL[:, 3:])
    )
    expected = matrix_to_quat(_rodrigues(0.05 * RESIDUAL[:, 3:]) @ quat_to_matrix(q_mid))
    assert quat_angle(out[:, 3:], expected).max() < 1e-5


def test_residual_is_clipped_and_position_bounded_by_env():
    comp = PoseComposition(0.5, 0.1, alpha_key=None, beta_key=None)
    env = TransformedEnv(PoseLagEnv(workspace=0.05), _hold_nominal())
    env.append_transform(comp)
    check_env_specs(env)
    td = env.reset()
    td["nominal_pose"] = td["ee_pose"].clone()
    td["action"] = torch.tensor([3.0, -3.0, 0.0, 0.0, 0.0, 0.0])
    sent = comp.inv(td.clone())["action"]
    z = min(float(td["ee_pose"][2]), 0.05)  # the start lies above the 5 cm box: clipped too
    assert sent[:3].tolist() == pytest.approx([0.05, -0.05, z])


class _CaptureEnv(PoseLagEnv):
    """Records what the base env receives (TorchRL's CaptureEnv pattern)."""

    def _step(self, tensordict):
        self.received = tensordict["action"].clone()
        return super()._step(tensordict)


class _HoldNominal(torch.nn.Module):
    def forward(self, ee_pose):
        target = ee_pose.clone()
        target[..., 2] = target[..., 2] - 0.01
        return target


def _hold_nominal():
    return NominalPolicy(
        TensorDictModule(_HoldNominal(), ["ee_pose"], ["nominal_pose"]), out_key="nominal_pose"
    )


def test_env_action_recorded_and_replay_buffer_stores_residual():
    base = _CaptureEnv(batch_size=(2,), horizon=5, dtype=torch.float64)
    env = make_residual_env(base, _hold_nominal(), TimeGate(2), PoseComposition(0.01, 0.1))
    assert env.action_spec.shape == (2, 6) and base.action_spec.shape == (2, 7)
    td = env.reset()
    residual = torch.full((2, 6), 0.5)
    td["action"] = residual
    out = env.step(td)
    assert base.received.dtype == torch.float64  # DoubleToFloat's inverse runs after the composition
    assert torch.equal(out["action"], residual)  # the agent's residual stays under "action"
    torch.testing.assert_close(out["next", "env_action"], base.received.float())
    # at t = 0 TimeGate gives alpha = 0, beta = 1: current pose + residual
    expected_p = td["ee_pose"][:, :3] + 0.005
    torch.testing.assert_close(out["next", "env_action"][:, :3], expected_p)
    assert out["alpha"].tolist() == [[0.0], [0.0]] and out["beta"].tolist() == [[1.0], [1.0]]
    rollout = env.rollout(4)
    buffer = ReplayBuffer(storage=LazyTensorStorage(16))
    buffer.extend(rollout.reshape(-1))
    sample = buffer.sample(4)
    assert sample["action"].shape == (4, 6) and sample["next", "env_action"].shape == (4, 7)
    assert {"alpha", "beta", "nominal_pose"} <= set(sample.keys())


def test_composition_spec_checks():
    with pytest.raises(ValueError, match="max_delta_pos"):
        PoseComposition(0.0, 0.1)
    with pytest.raises(ValueError, match="max_delta_rot"):
        PoseComposition(0.01, (0.1, 0.1))
    # missing alpha: named at spec time
    env = TransformedEnv(PoseLagEnv(), _hold_nominal())
    env.append_transform(PoseComposition(0.01, 0.1))
    with pytest.raises(ValueError, match="'alpha'"):
        _ = env.observation_spec
    # the env action is not a pose
    env = TransformedEnv(_VectorEnv(), PoseComposition(0.01, 0.1, alpha_key=None, beta_key=None))
    with pytest.raises(ValueError, match=r"\[\*B, 7\]"):
        _ = env.action_spec


def test_non_unit_quaternion_and_bad_shapes_raise():
    comp = PoseComposition(0.02, 0.1)
    bad = CURRENT.clone()
    bad[:, 3:] *= 2
    with pytest.raises(ValueError, match="'ee_pose'.*non-unit"):
        _compose(comp, bad, NOMINAL, RESIDUAL, ONE, ONE)
    with pytest.raises(ValueError, match="'nominal_pose'.*\\[\\*B, 7\\]"):
        _compose(comp, CURRENT, NOMINAL[:, :6], RESIDUAL, ONE, ONE)
    with pytest.raises(ValueError, match="residual 'action'"):
        _compose(comp, CURRENT, NOMINAL, RESIDUAL[:, :5], ONE, ONE)
    td = TensorDict({"ee_pose": CURRENT, "nominal_pose": NOMINAL, "action": RESIDUAL}, batch_size=[N])
    with pytest.raises(ValueError, match="'alpha' is missing"):
        comp.inv(td)


# ----------------------------------------------------------------------------------------------------
# ResidualAction
class _VectorEnv(PoseLagEnv):
    """PoseLagEnv driven by a 3-D position action in [-0.5, 0.5] (orientation held)."""

    def _make_specs(self, workspace, dtype):
        super()._make_specs(workspace, dtype)
        from torchrl.data import Bounded

        self.action_spec = Bounded(-workspace, workspace, shape=(*self.batch_size, 3), dtype=dtype)

    def _step(self, tensordict):
        action = torch.cat([tensordict["action"], tensordict["ee_pose"][..., 3:]], -1)
        return super()._step(tensordict.clone(False).set("action", action))


class _Constant(torch.nn.Module):
    def forward(self, ee_pose):
        return torch.full_like(ee_pose[..., :3], 0.3)


def test_residual_action_values_and_clip():
    comp = ResidualAction(nominal_key="nominal_action", scale=0.4)
    env = make_residual_env(
        _VectorEnv(),
        NominalPolicy(TensorDictModule(_Constant(), ["ee_pose"], ["nominal_action"])),
        AlwaysOnGate(),
        comp,
    )
    check_env_specs(env)
    td = env.reset()
    sent = comp.inv(td.clone().set("action", torch.tensor([0.5, -1.0, 1.0])))["action"]
    # a = alpha a_nom + beta s a_res, clipped to the env's [-0.5, 0.5]
    torch.testing.assert_close(sent, torch.tensor([0.3 + 0.2, 0.3 - 0.4, 0.5]))
    td.update({"alpha": torch.tensor([0.5]), "beta": torch.tensor([0.0])})
    torch.testing.assert_close(
        comp.inv(td.clone().set("action", torch.ones(3)))["action"], torch.full((3,), 0.15)
    )
    with pytest.raises(ValueError, match="'beta' is missing"):
        comp.inv(td.clone().exclude("beta").set("action", torch.ones(3)))
    with pytest.raises(ValueError, match="nominal 'nominal_action' has shape"):
        comp.inv(td.clone().set("action", torch.ones(3)).set("nominal_action", torch.ones(4)))


def test_residual_action_nominal_of_wrong_size_at_spec_time():
    class _Wide(torch.nn.Module):
        def forward(self, ee_pose):
            return torch.zeros_like(ee_pose)  # 7 entries for a 3-D action

    nominal = NominalPolicy(TensorDictModule(_Wide(), ["ee_pose"], ["nominal_action"]))
    with pytest.raises(ValueError, match="nominal 'nominal_action' has shape"):
        make_residual_env(_VectorEnv(), nominal, None, ResidualAction(alpha_key=None, beta_key=None))


def test_mixed_gate_rows_match_row_by_row():
    """One batch mixing alpha in {0, 1}, fractional and out-of-range alphas equals composing row by row
    (whether the slerp is computed is decided per batch, the values per row)."""
    comp = PoseComposition(0.02, 0.1)
    alpha = torch.tensor([0.0, 1.0, 0.25, 1.5, -0.5, 1.0, 0.0, 0.75] * 2).unsqueeze(-1)  # [N, 1]
    beta = torch.linspace(0.0, 1.0, N).unsqueeze(-1)
    out = _compose(comp, CURRENT, NOMINAL, RESIDUAL, alpha, beta)
    rows = torch.cat(
        [_compose(comp, CURRENT[i : i + 1], NOMINAL[i : i + 1], RESIDUAL[i : i + 1], alpha[i : i + 1],
                  beta[i : i + 1]) for i in range(N)]
    )  # fmt: skip
    torch.testing.assert_close(out, rows, atol=1e-6, rtol=0)
    # alpha >= 1 takes the nominal orientation, alpha <= 0 the current one (then the residual rotation)
    both = _compose(comp, CURRENT, NOMINAL, torch.zeros(N, 6), alpha, beta)
    for i, a in enumerate(alpha.squeeze(-1).tolist()):
        if a >= 1.0:
            assert torch.equal(both[i, 3:], NOMINAL[i, 3:])
        elif a <= 0.0:
            assert torch.equal(both[i, 3:], CURRENT[i, 3:])


def test_fused_quaternion_ops_match_pytorch_kinematics():
    """The composition's quaternion product and exp map (``geometry``) give the values of
    ``pytorch_kinematics`` in float32 and float64, with broadcasting, and the identity at zero."""
    from pytorch_kinematics import transforms as pkt

    from torchrl_residual.geometry import axis_angle_to_quat, quat_apply, quat_multiply

    for dtype, atol in ((torch.float32, 1e-6), (torch.float64, 1e-12)):
        a, b = CURRENT[:, 3:].to(dtype), NOMINAL[:, 3:].to(dtype)
        torch.testing.assert_close(quat_multiply(a, b), pkt.quaternion_raw_multiply(a, b), atol=atol, rtol=0)
        torch.testing.assert_close(
            quat_multiply(a[:, None], b[None, :3]), pkt.quaternion_raw_multiply(a[:, None], b[None, :3]),
            atol=atol, rtol=0,
        )  # fmt: skip
        v = (3.0 * RESIDUAL[:, 3:]).to(dtype)
        torch.testing.assert_close(axis_angle_to_quat(v), pkt.axis_angle_to_quaternion(v), atol=atol, rtol=0)
        torch.testing.assert_close(quat_apply(a, v), pkt.quaternion_apply(a, v), atol=10 * atol, rtol=0)
        identity = torch.tensor([1.0, 0, 0, 0], dtype=dtype)
        assert torch.equal(axis_angle_to_quat(torch.zeros(3, dtype=dtype)), identity)
        for i in range(4):  # two unbatched quaternions: the matrix-vector path
            torch.testing.assert_close(
                quat_multiply(a[i], b[i]), pkt.quaternion_raw_multiply(a[i], b[i]), atol=atol, rtol=0
            )
            assert torch.equal(quat_multiply(identity, b[i]), b[i])
            assert torch.equal(quat_multiply(a[i], identity), a[i])
    zero = torch.zeros(3, requires_grad=True)
    axis_angle_to_quat(zero)[1].backward()
    torch.testing.assert_close(zero.grad, torch.tensor([0.5, 0.0, 0.0]))  # d(sin(|v|/2) v/|v|)/dv at 0


def test_gate_outputs_are_observations_not_state():
    env = make_residual_env(PoseLagEnv(), _hold_nominal(), AlwaysOnGate(), PoseComposition(0.02, 0.1))
    assert {"alpha", "beta"} <= set(env.full_observation_spec.keys())
    assert not {"alpha", "beta"} & set(env.full_state_spec.keys())
    check_env_specs(env, seed=0)


def test_unbatched_rows_match_the_batched_composition():
    """An unbatched env (batch size ``()``): every row composed alone equals the batched result, and the
    exact cases (beta = 0 with alpha in {0, 1}) stay exact."""
    comp = PoseComposition(0.02, (0.1, 0.2, 0.3))
    alpha = torch.tensor([0.0, 1.0, 0.25, 1.5, -0.5, 1.0, 0.0, 0.75] * 2).unsqueeze(-1)  # [N, 1]
    beta = torch.tensor([0.0, 0.0, 1.0, 0.5, 1.0, 1.0, 1.0, 0.0] * 2).unsqueeze(-1)
    batched = _compose(comp, CURRENT, NOMINAL, RESIDUAL, alpha, beta)
    for i in range(N):
        row = _compose(comp, CURRENT[i], NOMINAL[i], RESIDUAL[i], alpha[i], beta[i])  # batch_size ()
        assert row.shape == (7,)
        torch.testing.assert_close(row, batched[i], atol=1e-6, rtol=0)
        if beta[i] == 0.0 and alpha[i] in (0.0, 1.0):  # hold the interpolant exactly
            assert torch.equal(row, NOMINAL[i] if alpha[i] == 1.0 else CURRENT[i])
    bad = CURRENT[0].clone()
    bad[3:] *= 2
    with pytest.raises(ValueError, match="'ee_pose'.*non-unit"):
        _compose(comp, bad, NOMINAL[0], RESIDUAL[0], ONE[0], ZERO[0])
    nan = NOMINAL[0].clone()
    nan[4] = float("nan")
    with pytest.raises(ValueError, match="'nominal_pose'.*non-unit"):
        _compose(comp, CURRENT[0], nan, RESIDUAL[0], ONE[0], ONE[0])
    # without the unit-norm check the values are the same
    unchecked = PoseComposition(0.02, (0.1, 0.2, 0.3), check_quaternions=False)
    for i in range(N):
        row = _compose(unchecked, CURRENT[i], NOMINAL[i], RESIDUAL[i], alpha[i], beta[i])
        torch.testing.assert_close(row, batched[i], atol=1e-6, rtol=0)
    # in float64 the rows keep the dtype and match to float64 rounding
    doubled = [x.double() for x in (CURRENT, NOMINAL, RESIDUAL, alpha, beta)]
    batched64 = _compose(comp, *doubled)
    for i in range(N):
        row = _compose(comp, *(x[i] for x in doubled))
        assert row.dtype == torch.float64
        torch.testing.assert_close(row, batched64[i], atol=1e-12, rtol=0)


def test_unbatched_rows_are_clipped_to_the_env_bounds_like_the_batched_env():
    """The unbatched composition clips the position to the env's bounds, as the batched one does."""
    gen = torch.Generator().manual_seed(1)
    single = TransformedEnv(PoseLagEnv(), PoseComposition(0.02, 0.1))
    batched = TransformedEnv(PoseLagEnv(batch_size=(N,)), PoseComposition(0.02, 0.1))
    low = single.base_env.full_action_spec["action"].space.low[:3]
    far = CURRENT.clone()
    far[:, :3] = low - 0.05 * torch.rand(N, 3, generator=gen)  # below the bounds: the clip acts
    rows = _compose(batched.transform, far, NOMINAL, RESIDUAL, ONE, ONE)
    assert torch.equal(rows[:, :3].amin(0) >= low, torch.ones(3, dtype=torch.bool))
    for i in range(N):
        row = _compose(single.transform, far[i], NOMINAL[i], RESIDUAL[i], ONE[i], ONE[i])
        torch.testing.assert_close(row, rows[i], atol=1e-6, rtol=0)


def test_composition_in_float64_and_a_float64_residual():
    comp = PoseComposition(0.02, 0.1)
    ref = _compose(comp, CURRENT, NOMINAL, RESIDUAL, ONE, ONE)
    out = _compose(comp, CURRENT.double(), NOMINAL.double(), RESIDUAL.double(), ONE, ONE)
    assert out.dtype == torch.float64
    torch.testing.assert_close(out.float(), ref, atol=1e-6, rtol=0)
    mixed = _compose(comp, CURRENT, NOMINAL, RESIDUAL.double(), ONE, ONE)  # the residual's dtype comes back
    assert mixed.dtype == torch.float64
    torch.testing.assert_close(mixed.float(), ref, atol=1e-6, rtol=0)


if __name__ == "__main__":
    pytest.main([__file__, "-q"])
