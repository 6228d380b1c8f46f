"""Tests of the Cartesian impedance controller (paper Sec. III-A): the law, its limits, both Jacobian
backends, free-space tracking with low and high gains, and input validation."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest
import torch
from dm_control import mjcf

from torchrl_residual import geometry
from torchrl_residual.envs.robot import panda as P
from torchrl_residual.envs.robot.controller import CartesianImpedanceController
from torchrl_residual.envs.robot.gains import ImpedanceGains, UnmodelledEffects
from torchrl_residual.envs.robot.impedance_law import impedance_torque
from torchrl_residual.envs.scene.board import build_arena


@pytest.fixture(scope="module")
def base_physics():
    arena, _, _ = build_arena()
    return mjcf.Physics.from_mjcf_model(arena.mjcf_model)


@pytest.fixture
def physics(base_physics):
    """A fresh copy (own model: tests may change friction) at the home configuration."""
    ph = base_physics.copy(share_model=False)
    ph.data.qpos[:7] = P.HOME_QPOS
    ph.data.qvel[:] = 0.0
    ph.forward()
    return ph


def make(physics, gains=None, effects=None, **kw):
    return CartesianImpedanceController(physics.model.ptr, physics.data.ptr, gains, effects, **kw)


def run(ctrl, physics, ticks):
    """``ticks`` 1 ms steps as dm_control's legacy step does: law, then mj_step2 + mj_step1."""
    m, d = physics.model.ptr, physics.data.ptr
    for _ in range(ticks):
        ctrl.compute(write_ctrl=True)
        mujoco.mj_step2(m, d)
        mujoco.mj_step1(m, d)


def offset_pose(pose, dp=(0.0, 0.0, 0.0), rotvec=(0.0, 0.0, 0.0)):
    """``pose`` moved by ``dp`` (world) and rotated by ``exp(rotvec)`` (world frame, left)."""
    q = geometry.quat_multiply(
        geometry.axis_angle_to_quat(torch.tensor(rotvec, dtype=torch.float64)), torch.from_numpy(pose[3:])
    )
    return np.concatenate([pose[:3] + np.asarray(dp), q.numpy()])


# -------------------------------------------------------------------------------- the law
def test_law_against_hand_computation():
    """J = [I6 | 0]: the wrench maps to the first 6 joints, the null space is joint 7 alone."""
    gains = ImpedanceGains(
        translational_stiffness=(100.0, 200.0, 300.0),
        rotational_stiffness=10.0,
        nullspace_stiffness=4.0,
        regularization=0.0,
    )
    J = np.concatenate([np.eye(6), np.zeros((6, 1))], 1)
    pos_err = np.array([0.01, -0.02, 0.03])
    rot_err = np.array([0.1, 0.0, -0.2])
    dq = np.array([0.1, 0.2, 0.0, 0.0, -0.1, 0.5, 2.0])
    bias = np.arange(7.0)
    e_ns = np.array([0.0, 0, 0, 0, 0, 0, 0.25])
    tau = impedance_torque(J, pos_err, rot_err, dq, bias, gains, nullspace_err=e_ns)
    # by hand: F = K e - D J dq, D = 2 sqrt(K) = (20, 28.284, 34.641, 6.325, 6.325, 6.325)
    F = np.array(
        [
            100 * 0.01 - 20 * 0.1,
            200 * -0.02 - 2 * math.sqrt(200) * 0.2,
            300 * 0.03,
            10 * 0.1,
            0.0 - 2 * math.sqrt(10) * -0.1,
            10 * -0.2 - 2 * math.sqrt(10) * 0.5,
        ]
    )
    # null space of joint 7: k_ns e - d_ns dq = 4 * 0.25 - 4 * 2.0 = -7
    expected = np.concatenate([F, [-7.0]]) + bias
    np.testing.assert_allclose(tau, expected, atol=1e-12)
    # torch, batched [2, 3]: the same numbers
    args = [torch.from_numpy(a).expand(2, 3, *a.shape) for a in (J, pos_err, rot_err, dq, bias, e_ns)]
    tau_t = impedance_torque(*args[:5], gains, nullspace_err=args[5])
    assert tau_t.shape == (2, 3, 7)
    np.testing.assert_allclose(tau_t.numpy(), np.broadcast_to(expected, (2, 3, 7)), atol=1e-12)


def test_damping_dissipates_energy():
    """With zero errors the law's power tau . dq is negative (the paper's printed "+ D J dq" would be
    positive)."""
    rng = np.random.default_rng(0)
    J = rng.normal(size=(64, 6, 7))
    dq = rng.normal(size=(64, 7))
    zeros3, zeros7 = np.zeros((64, 3)), np.zeros((64, 7))
    for gains in (ImpedanceGains.low(), ImpedanceGains.high()):
        tau = impedance_torque(J, zeros3, zeros3, dq, zeros7, gains, nullspace_err=zeros7)
        power = (tau * dq).sum(-1)
        assert (power < 0).all()


def test_torque_rate_and_torque_clipping():
    gains = ImpedanceGains.high()
    J = np.concatenate([np.eye(6), np.zeros((6, 1))], 1)
    limits = np.array([87.0] * 4 + [12.0] * 3)
    big = np.full(3, 1.0)  # 1 m and 1 rad errors: 2000 N, 100 N·m
    tau_free = impedance_torque(J, big, big, np.zeros(7), np.zeros(7), gains)
    np.testing.assert_allclose(tau_free[:6], [2000, 2000, 2000, 100, 100, 100])
    tau_clip = impedance_torque(J, big, big, np.zeros(7), np.zeros(7), gains, torque_limits=limits)
    np.testing.assert_allclose(tau_clip, [87, 87, 87, 87, 12, 12, 0])
    prev = np.array([0.0, 86.5, -3.0, 0.0, 0.0, 0.0, 0.0])
    tau_rate = impedance_torque(
        J, big, big, np.zeros(7), np.zeros(7), gains, tau_prev=prev, torque_limits=limits, dt=1e-3
    )
    np.testing.assert_allclose(tau_rate, [1.0, 87.0, -2.0, 1.0, 1.0, 1.0, 0.0])


def test_rate_and_torque_limits_hold_in_simulation(physics):
    """A 10 cm, 0.5 rad set-point jump with the stiff gains: every tick's command moves by <= 1 N·m."""
    ctrl = make(physics, ImpedanceGains.high(filter_alpha=1.0))  # no filter: the full jump at once
    ctrl.set_target(offset_pose(ctrl.tcp_pose(), (0.1, 0.0, 0.0), (0.0, 0.0, 0.5)))
    taus = [ctrl.compute()]
    m, d = physics.model.ptr, physics.data.ptr
    for _ in range(300):
        d.ctrl[:7] = taus[-1]
        mujoco.mj_step2(m, d)
        mujoco.mj_step1(m, d)
        taus.append(ctrl.compute())
    taus = np.array(taus)  # [301, 7]
    steps = np.abs(np.diff(taus, axis=0))
    assert steps.max() <= 1.0 + 1e-9
    assert np.isclose(steps.max(), 1.0)  # the limiter was active
    assert np.all(np.abs(taus) <= P.TORQUE_LIMITS + 1e-12)


def test_controller_tick_equals_pure_law(physics):
    """The lean per-tick implementation computes exactly impedance_torque on the MuJoCo state."""
    rng = np.random.default_rng(1)
    gains = ImpedanceGains.high(max_torque_rate=math.inf)
    ctrl = make(physics, gains)
    m, d = physics.model.ptr, physics.data.ptr
    q_ns = ctrl.q_nullspace
    for _ in range(3):
        d.qpos[:7] = P.HOME_QPOS + rng.normal(scale=0.2, size=7)
        d.qvel[:7] = rng.normal(scale=0.3, size=7)
        mujoco.mj_forward(m, d)
        ctrl.reset(
            q_ns,
            offset_pose(ctrl.tcp_pose(), rng.normal(scale=0.005, size=3), rng.normal(scale=0.02, size=3)),
        )
        tau = ctrl.compute()
        J = ctrl.jacobian()
        pos_err, rot_err = ctrl.state_errors()
        # the controller's bias: qfrc_bias less the red shape's gravity torque J_com^T (-m g)
        jac_com = np.zeros((3, m.nv))
        block = P.PREFIX + P.RED_SHAPE_BODY
        mujoco.mj_jacSubtreeCom(m, d, jac_com, m.body(block).id)
        bias = d.qfrc_bias[:7] - jac_com[:, :7].T @ (-m.body_subtreemass[m.body(block).id] * m.opt.gravity)
        np.testing.assert_allclose(ctrl.bias_model(), bias, atol=1e-10)
        expected = impedance_torque(
            J,
            pos_err,
            rot_err,
            d.qvel[:7],
            bias,
            gains,
            nullspace_err=q_ns - d.qpos[:7],
            torque_limits=ctrl.torque_limits,
        )
        np.testing.assert_allclose(tau, expected, atol=1e-9)
        # the errors are the paper's p_des - p and q_des ⊖ q (geometry.quat_difference)
        sp = torch.from_numpy(ctrl.setpoint)
        cur = torch.from_numpy(ctrl.tcp_pose())
        np.testing.assert_allclose(rot_err, geometry.quat_difference(sp[3:], cur[3:]).numpy(), atol=1e-9)
        np.testing.assert_allclose(pos_err, (sp[:3] - cur[:3]).numpy(), atol=1e-12)


def test_extra_degrees_of_freedom_in_the_scene(physics):
    """A free body in the scene (nv = 13, the arm's columns a slice of the Jacobian): the same torques."""
    arena, _, _ = build_arena()
    body = arena.mjcf_model.worldbody.add("body", name="loose_cube", pos=[-0.5, 0.5, 0.05])
    body.add("freejoint")
    body.add("geom", type="box", size=[0.02] * 3, mass=0.1)
    other = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    assert other.model.nv == 13
    other.data.qpos[:7] = P.HOME_QPOS
    other.forward()
    pose = offset_pose(make(physics).tcp_pose(), (0.01, 0.02, -0.01), (0.1, 0.0, 0.0))
    taus = []
    for ph in (physics, other):
        ctrl = make(ph, ImpedanceGains.high())
        ctrl.reset(P.HOME_QPOS, pose)
        taus.append(ctrl.compute())
    np.testing.assert_allclose(taus[1], taus[0], atol=1e-9)


def test_setpoint_filter_first_order_and_slerp(physics):
    ctrl = make(physics)
    x0 = ctrl.tcp_pose()
    target = offset_pose(x0, (0.1, 0.0, 0.0), (0.0, 0.0, 0.5))
    ctrl.set_target(target)
    for _ in range(100):
        ctrl.compute()  # no physics step: the filter alone
    w = 1.0 - 0.995**100
    sp = ctrl.setpoint
    np.testing.assert_allclose(sp[:3], x0[:3] + w * (target[:3] - x0[:3]), atol=1e-12)
    expected_q = geometry.quat_slerp(torch.from_numpy(x0[3:]), torch.from_numpy(target[3:]), w)
    assert geometry.quat_angle(torch.from_numpy(sp[3:]), expected_q).item() < 1e-9


# -------------------------------------------------------------------------------- backends
def test_backends_same_torque_at_random_configurations(physics):
    rng = np.random.default_rng(2)
    c_mj = make(physics, backend="mujoco")
    c_pk = make(physics, backend="pytorch_kinematics")
    m, d = physics.model.ptr, physics.data.ptr
    for _ in range(5):
        d.qpos[:7] = rng.uniform(P.JOINT_POSITION_LOWER, P.JOINT_POSITION_UPPER)
        d.qvel[:7] = rng.normal(scale=0.5, size=7)
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(c_pk.jacobian(), c_mj.jacobian(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(c_pk.tcp_pose(), c_mj.tcp_pose(), rtol=0, atol=1e-9)
        pose = offset_pose(c_mj.tcp_pose(), (0.01, -0.02, 0.0), (0.05, 0.0, 0.1))
        for c in (c_mj, c_pk):
            c.reset(P.HOME_QPOS, pose)
        np.testing.assert_allclose(c_pk.compute(), c_mj.compute(), rtol=0, atol=1e-9)


def _episode(physics, backend, ticks):
    ctrl = make(physics, ImpedanceGains.low(), backend=backend)
    ctrl.set_target(offset_pose(ctrl.tcp_pose(), (0.03, -0.02, -0.04), (0.0, 0.1, 0.2)))
    run(ctrl, physics, ticks)
    return ctrl.tcp_pose()


@pytest.mark.parametrize("seconds", [0.5, pytest.param(3.0, marks=pytest.mark.slow)])
def test_backends_same_episode(physics, base_physics, seconds):
    other = base_physics.copy(share_model=False)
    other.data.qpos[:7] = P.HOME_QPOS
    other.forward()
    end_mj = _episode(physics, "mujoco", int(seconds * 1000))
    end_pk = _episode(other, "pytorch_kinematics", int(seconds * 1000))
    assert np.linalg.norm(end_mj[:3] - end_pk[:3]) < 1e-9
    assert geometry.quat_angle(torch.from_numpy(end_mj[3:]), torch.from_numpy(end_pk[3:])).item() < 1e-7


# -------------------------------------------------------------------------------- tracking
def _steady_error(physics, gains, effects=None, seconds=3.0):
    ctrl = make(physics, gains, effects)
    target = offset_pose(ctrl.tcp_pose(), (0.03, 0.02, -0.03), (0.0, 0.0, 0.1))
    ctrl.set_target(target)
    run(ctrl, physics, int(seconds * 1000))
    pose = ctrl.tcp_pose()
    angle = geometry.quat_angle(torch.from_numpy(pose[3:]), torch.from_numpy(target[3:])).item()
    return pose[:3] - target[:3], angle, ctrl


def test_low_gains_imprecise_high_gains_ten_times_tighter(physics, base_physics):
    err_low, ang_low, ctrl = _steady_error(physics, ImpedanceGains.low())
    stiff = base_physics.copy(share_model=False)
    stiff.data.qpos[:7] = P.HOME_QPOS
    stiff.forward()
    err_high, ang_high, _ = _steady_error(stiff, ImpedanceGains.high())
    sag = ctrl.block_mass * 9.81 / 200.0  # the unmodelled block's weight on the 200 N/m spring: ~4.9 mm
    assert 1e-3 < np.linalg.norm(err_low) < 2e-2  # mm-scale, imprecise
    # the TCP sags below where it ends with the block's mass known (joint stiction hides the absolute sag)
    known = base_physics.copy(share_model=False)
    known.data.qpos[:7] = P.HOME_QPOS
    known.forward()
    err_known, _, _ = _steady_error(known, ImpedanceGains.low(), UnmodelledEffects(unknown_block_mass=False))
    assert -1.5 * sag < err_low[2] - err_known[2] < -0.5 * sag
    # about 10x tighter with 10x the stiffness (1.1 mm here against 12 mm: joint stiction sets both)
    assert np.linalg.norm(err_high) < min(1.5e-3, 0.15 * np.linalg.norm(err_low))
    assert ang_high < ang_low


def _home_physics(effects=None):
    arena, _, _ = build_arena(effects=effects)
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    physics.data.qpos[:7] = P.HOME_QPOS
    physics.forward()
    return physics


def test_known_block_mass_and_no_friction_track_better(physics):
    err_all, _, _ = _steady_error(physics, ImpedanceGains.low())
    ideal = _home_physics(UnmodelledEffects.none())
    err_none, _, ctrl = _steady_error(ideal, ImpedanceGains.low(), UnmodelledEffects.none())
    assert np.all(ideal.model.dof_frictionloss[:7] == 0.0)
    assert ctrl.block_ids == ()
    assert np.linalg.norm(err_none) < 0.5 * np.linalg.norm(err_all)


def test_joint_friction_scale_is_applied_where_the_model_is_built(physics):
    compiled = _home_physics(UnmodelledEffects(joint_friction_scale=1.0)).model.dof_frictionloss[:7].copy()
    assert compiled.min() > 0.1  # the MJCF's fitted Coulomb friction, 0.13-0.39 N m
    np.testing.assert_array_equal(physics.model.dof_frictionloss[:7], 1.75 * compiled)  # the default scale
    half, none = UnmodelledEffects(joint_friction_scale=0.5), UnmodelledEffects.none()
    for effects, scale in ((half, 0.5), (none, 0.0)):
        model = _home_physics(effects).model
        np.testing.assert_array_equal(model.dof_frictionloss[:7], scale * compiled)
        np.testing.assert_array_equal(model.dof_frictionloss[7:], physics.model.dof_frictionloss[7:])
    before = physics.model.dof_frictionloss.copy()
    make(physics, effects=half)  # the controller leaves the model alone
    make(physics, effects=none)
    np.testing.assert_array_equal(physics.model.dof_frictionloss, before)
    for bad in (-0.1, float("nan"), float("inf"), True, "2"):
        with pytest.raises(ValueError, match="joint_friction_scale"):
            UnmodelledEffects(joint_friction_scale=bad)
    with pytest.raises(ValueError, match="effects"):
        build_arena(effects="none")


# -------------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "key, value",
    [
        ("translational_stiffness", -1.0),
        ("rotational_stiffness", (1.0, -2.0, 3.0)),
        ("translational_damping", float("nan")),
        ("nullspace_stiffness", -5.0),
        ("filter_alpha", 0.0),
        ("max_torque_rate", -1.0),
    ],
)
def test_invalid_gains_name_the_key(key, value):
    with pytest.raises(ValueError, match=key):
        ImpedanceGains(**{key: value})


def test_invalid_inputs_raise(physics):
    with pytest.raises(ValueError, match="gains preset"):
        ImpedanceGains.preset("medium")
    with pytest.raises(ValueError, match="grasp_position_error"):
        UnmodelledEffects(grasp_position_error=(0.0, 0.0))
    with pytest.raises(ValueError, match="backend"):
        make(physics, backend="numpy")
    with pytest.raises(ValueError, match="site"):
        make(physics, site="no_such_site")
    ctrl = make(physics)
    pose = ctrl.tcp_pose()
    bad = pose.copy()
    bad[0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        ctrl.set_target(bad)
    with pytest.raises(ValueError, match="shape"):
        ctrl.set_target(pose[:6])
    with pytest.raises(ValueError, match="quaternion"):
        ctrl.set_target(np.concatenate([pose[:3], [2.0, 0.0, 0.0, 0.0]]))
    np.testing.assert_allclose(ctrl.target, pose)  # the rejected set-points left the target alone


def test_presets_and_grasp_error():
    high = ImpedanceGains.preset("high")
    assert high.translational_stiffness == (2000.0,) * 3 and high.rotational_stiffness == (100.0,) * 3
    np.testing.assert_allclose(high.damping(), 2 * np.sqrt([2000.0] * 3 + [100.0] * 3))
    # an automatic damping follows a replaced stiffness; an explicit one stays
    softer = dataclasses.replace(high, translational_stiffness=500.0)
    np.testing.assert_allclose(softer.damping()[:3], 2 * np.sqrt(500.0))
    fixed = dataclasses.replace(ImpedanceGains(translational_damping=7.0), translational_stiffness=900.0)
    np.testing.assert_allclose(fixed.damping(), [7.0] * 3 + [2 * np.sqrt(10.0)] * 3)
    assert ImpedanceGains().nullspace_damping_value == pytest.approx(2 * np.sqrt(5.0))
    eff = UnmodelledEffects()
    true_grasp = np.array([0.035, 0.035, 0.08, 0.0, 1.0, 0.0, 0.0])
    assumed = eff.assumed_grasp(true_grasp)
    # X_II' X_IE: the TCP position is rotated by 1 deg about z and shifted by (+1.0, -0.5, 0) mm
    c, s = math.cos(math.radians(1.0)), math.sin(math.radians(1.0))
    np.testing.assert_allclose(
        assumed[:3], [c * 0.035 - s * 0.035 + 0.001, s * 0.035 + c * 0.035 - 0.0005, 0.08], atol=1e-12
    )
