"""Tests of our Panda MJCF: DH kinematics, the pytorch-kinematics chain, dynamics facts, names, IK."""

from __future__ import annotations

import itertools

import mujoco
import numpy as np
import pytest
import torch
from dm_control import mjcf

from torchrl_residual.demos import GOAL_POSE as _GOAL
from torchrl_residual.demos import StartRegion
from torchrl_residual.envs.poses import pose_mul as _pose_mul
from torchrl_residual.envs.robot import kinematics, panda
from torchrl_residual.envs.scene.board import SceneConfig, build_arena

GOAL_POSE = _GOAL.numpy()  # [7] the inserted pose of I in T


@pytest.fixture(scope="module")
def world():
    arena, robot, board = build_arena()
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    return physics, robot, board


def _random_q(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(panda.JOINT_POSITION_LOWER, panda.JOINT_POSITION_UPPER, size=(n, 7))


def _site_transform(physics, site: str) -> np.ndarray:
    m, d = physics.model.ptr, physics.data.ptr
    sid = kinematics.resolve_name(m, mujoco.mjtObj.mjOBJ_SITE, site)
    t = np.eye(4)
    t[:3, :3] = d.site_xmat[sid].reshape(3, 3)
    t[:3, 3] = d.site_xpos[sid]
    return t


def _rotation_angle(r1: np.ndarray, r2: np.ndarray) -> float:
    c = (np.trace(r1.T @ r2) - 1.0) / 2.0
    # arccos is ill-conditioned near 1: use the norm of the skew part instead
    skew = r1.T @ r2 - r2.T @ r1
    s = np.linalg.norm([skew[2, 1], skew[0, 2], skew[1, 0]]) / 2.0
    return float(np.arctan2(s, c))


@pytest.mark.parametrize("frame, site", [("flange", panda.FLANGE_SITE), ("tcp", panda.TCP_SITE)])
def test_mjcf_forward_kinematics_matches_dh_table(world, frame, site):
    physics, robot, _ = world
    qs = _random_q(25, seed=1)
    dh = kinematics.dh_forward_kinematics(torch.as_tensor(qs, dtype=torch.float64), frame=frame).numpy()
    assert dh.shape == (25, 4, 4)
    for q, t_dh in zip(qs, dh):
        robot.set_joint_positions(physics, q)
        t_mj = _site_transform(physics, site)
        assert np.abs(t_mj[:3, 3] - t_dh[:3, 3]).max() < 1e-6
        assert _rotation_angle(t_mj[:3, :3], t_dh[:3, :3]) < 1e-6


def test_dh_home_flange_height_and_validation():
    # all-zero configuration is the stretched arm: flange at x = 0.088, z = 0.333 + 0.316 + 0.384 - 0.107
    t = kinematics.dh_forward_kinematics(torch.zeros(7, dtype=torch.float64), frame="flange")
    np.testing.assert_allclose(t[:3, 3].numpy(), [0.088, 0.0, 0.333 + 0.316 + 0.384 - 0.107], atol=1e-12)
    with pytest.raises(ValueError, match="q"):
        kinematics.dh_forward_kinematics(torch.zeros(6))
    with pytest.raises(ValueError, match="frame"):
        kinematics.dh_forward_kinematics(torch.zeros(7), frame="elbow")


def test_pk_chain_matches_mujoco_pose_and_jacobian(world):
    physics, robot, _ = world
    chain = kinematics.build_chain(physics)
    assert chain.n_joints == 7
    assert chain.get_joint_parameter_names() == [panda.PREFIX + n for n in panda.JOINT_NAMES]
    qs = _random_q(16, seed=2)
    jac_pk, pose_pk = chain.jacobian(torch.as_tensor(qs), ret_eef_pose=True)  # [16, 6, 7], [16, 4, 4]
    m, d = physics.model.ptr, physics.data.ptr
    sid = kinematics.resolve_name(m, mujoco.mjtObj.mjOBJ_SITE, panda.TCP_SITE)
    dofs = [m.joint(panda.PREFIX + n).dofadr[0] for n in panda.JOINT_NAMES]
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for q, jac, pose in zip(qs, jac_pk.numpy(), pose_pk.numpy()):
        robot.set_joint_positions(physics, q)
        mujoco.mj_jacSite(m, d, jacp, jacr, sid)
        jac_mj = np.concatenate([jacp[:, dofs], jacr[:, dofs]])
        assert np.abs(jac - jac_mj).max() < 1e-6
        t_mj = _site_transform(physics, panda.TCP_SITE)
        assert np.abs(pose[:3, 3] - t_mj[:3, 3]).max() < 1e-6
        assert _rotation_angle(pose[:3, :3], t_mj[:3, :3]) < 1e-6
    # built from a bare MjModel too, with entity-local names resolved
    chain2 = kinematics.build_chain(physics.model.ptr, end_site="flange")
    assert chain2.n_joints == 7


def test_build_chain_rejects_bad_input(world):
    physics, _, _ = world
    with pytest.raises(ValueError, match="physics_or_model"):
        kinematics.build_chain("model.xml")
    with pytest.raises(ValueError, match="no_such_site"):
        kinematics.build_chain(physics, end_site="no_such_site")


def test_masses_inertias_and_limits(world):
    physics, robot, _ = world
    m = physics.model.ptr
    link_masses = [m.body(panda.PREFIX + f"link{i}").mass[0] for i in range(8)]
    np.testing.assert_allclose(
        link_masses,
        [0.629769, 4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555, 0.735522],
        rtol=1e-9,
    )
    assert m.body(panda.PREFIX + "hand").mass[0] == pytest.approx(panda.HAND_MASS)
    assert robot.red_shape_mass(physics) == pytest.approx(SceneConfig().red_shape_mass)
    # principal moments of the identified inertia tensors (Ixx Iyy Izz Ixy Ixz Iyz) survive compilation
    full = {
        1: (0.70337, 0.70661, 0.009117, -0.000139, 0.006772, 0.019169),
        4: (0.025853, 0.019552, 0.028323, 0.007796, -0.001332, 0.008641),
        7: (0.012516, 0.010027, 0.004815, -0.000428, -0.001196, -0.000741),
    }
    for i, (xx, yy, zz, xy, xz, yz) in full.items():
        eig = np.linalg.eigvalsh(np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]]))
        compiled = np.sort(m.body(panda.PREFIX + f"link{i}").inertia)
        np.testing.assert_allclose(compiled, eig, rtol=1e-6)
    assert np.all(m.body_gravcomp == 0)  # no gravity compensation by the simulator
    actuators = [m.actuator(panda.PREFIX + n) for n in panda.ACTUATOR_NAMES]
    ranges = np.array([a.ctrlrange for a in actuators])
    np.testing.assert_array_equal(ranges[:, 1], panda.TORQUE_LIMITS)
    np.testing.assert_array_equal(ranges[:, 0], -panda.TORQUE_LIMITS)
    np.testing.assert_array_equal(panda.TORQUE_LIMITS, [87, 87, 87, 87, 12, 12, 12])
    assert all(a.trntype[0] == mujoco.mjtTrn.mjTRN_JOINT and a.gear[0] == 1.0 for a in actuators)
    assert all(m.actuator_gaintype[a.id] == mujoco.mjtGain.mjGAIN_FIXED for a in actuators)
    assert all(m.actuator_biastype[a.id] == mujoco.mjtBias.mjBIAS_NONE for a in actuators)
    joints = [m.joint(panda.PREFIX + n) for n in panda.JOINT_NAMES]
    np.testing.assert_array_equal([j.range[0] for j in joints], panda.JOINT_POSITION_LOWER)
    np.testing.assert_array_equal([j.range[1] for j in joints], panda.JOINT_POSITION_UPPER)
    dofs = [j.dofadr[0] for j in joints]
    assert np.all(m.dof_damping[dofs] >= 0) and np.all(m.dof_frictionloss[dofs] > 0)


def test_red_shape_mass_is_configurable():
    arena, robot, _ = build_arena(SceneConfig(red_shape_mass=0.25))
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    assert robot.red_shape_mass(physics) == pytest.approx(0.25)


def test_every_name_is_unique(world):
    physics, _, _ = world
    m = physics.model.ptr
    for objtype, count in [
        (mujoco.mjtObj.mjOBJ_BODY, m.nbody),
        (mujoco.mjtObj.mjOBJ_GEOM, m.ngeom),
        (mujoco.mjtObj.mjOBJ_JOINT, m.njnt),
        (mujoco.mjtObj.mjOBJ_ACTUATOR, m.nu),
    ]:
        names = [mujoco.mj_id2name(m, objtype, i) or "" for i in range(count)]
        named = [n for n in names if n]
        assert len(named) == len(set(named)), objtype
    bodies_and_sites = [m.body(i).name for i in range(m.nbody)] + [m.site(i).name for i in range(m.nsite)]
    assert len(bodies_and_sites) == len(set(bodies_and_sites))
    assert m.nu == 7 and m.nq == 7  # the red shape is rigid: no free joint, no weld


def test_grasp_pose_is_the_designed_one(world):
    physics, robot, _ = world
    robot.set_joint_positions(physics, _random_q(1, seed=3)[0])
    x_ie = robot.grasp_pose(physics)
    s = SceneConfig().cube_size
    np.testing.assert_allclose(x_ie[:3], [s, s, 2 * s + 0.01], atol=1e-9)
    assert abs(abs(np.dot(x_ie[3:], panda.GRASP_QUAT)) - 1.0) < 1e-9
    np.testing.assert_allclose(x_ie, panda.grasp_pose_from_config(SceneConfig()), atol=1e-9)


def test_home_qpos_puts_red_shape_above_goal(world):
    physics, robot, board = world
    assert np.all(panda.HOME_QPOS > panda.JOINT_POSITION_LOWER)
    assert np.all(panda.HOME_QPOS < panda.JOINT_POSITION_UPPER)
    robot.set_joint_positions(physics, panda.HOME_QPOS)
    x_wi = robot.interest_pose(physics)
    expected = board.target_pose(physics)[:3] + [0.0, 0.0, 0.15]
    assert np.abs(x_wi[:3] - expected).max() < 1e-3  # rounding of HOME_QPOS to 1e-4 rad
    assert 2 * np.degrees(np.arccos(min(1.0, abs(x_wi[3])))) < 0.1


def test_ik_converges_in_the_start_region(world):
    physics, robot, board = world
    region = StartRegion()
    starts = region.sample(8, torch.Generator().manual_seed(0)).double().numpy()  # I in T
    # plus the extreme corners of the position box with the largest rotation
    corners = []
    c, h, a = np.array(region.center), np.array(region.half_extent), np.radians(region.max_angle_deg)
    for signs in itertools.product((-1.0, 1.0), repeat=3):
        quat = np.empty(4)
        mujoco.mju_axisAngle2Quat(quat, np.array(signs) * a / np.linalg.norm(a), np.linalg.norm(a))
        corners.append(np.concatenate([c + np.array(signs) * h, quat]))
    x_wt = board.target_pose(physics)
    robot.set_joint_positions(physics, panda.HOME_QPOS)
    x_ie = robot.grasp_pose(physics)
    qpos_before = physics.data.qpos.copy()
    for x_ti in list(starts) + corners:
        target = _pose_mul(_pose_mul(x_wt, x_ti), x_ie)  # X_WE = X_WT X_TI X_IE
        res = kinematics.solve_ik(physics, target, panda.HOME_QPOS, return_info=True)
        assert res.converged and res.position_error < 1e-4 and np.degrees(res.rotation_error) < 0.1
        assert np.all(res.qpos >= panda.JOINT_POSITION_LOWER)
        assert np.all(res.qpos <= panda.JOINT_POSITION_UPPER)
        robot.set_joint_positions(physics, res.qpos)
        t = _site_transform(physics, panda.TCP_SITE)
        assert np.abs(t[:3, 3] - target[:3]).max() < 1e-4
        robot.set_joint_positions(physics, qpos_before)
    np.testing.assert_array_equal(physics.data.qpos, qpos_before)  # solve_ik leaves physics alone
    # the goal itself
    goal = _pose_mul(_pose_mul(x_wt, GOAL_POSE), x_ie)
    assert kinematics.solve_ik(physics, goal, panda.HOME_QPOS, return_info=True).converged


def test_ik_failure_and_bad_input(world):
    physics, _, _ = world
    far = np.array([2.0, 0.0, 0.5, 0.0, 1.0, 0.0, 0.0])  # out of reach
    with pytest.raises(kinematics.IKConvergenceError, match="no convergence"):
        kinematics.solve_ik(physics, far, panda.HOME_QPOS, max_iterations=50)
    res = kinematics.solve_ik(
        physics, far, panda.HOME_QPOS, max_iterations=50, raise_on_failure=False, return_info=True
    )
    assert not res.converged and res.position_error > 0.5
    with pytest.raises(ValueError, match="target_pose_world"):
        kinematics.solve_ik(physics, np.zeros(7), panda.HOME_QPOS)
    with pytest.raises(ValueError, match="target_pose_world"):
        kinematics.solve_ik(physics, np.full(7, np.nan), panda.HOME_QPOS)
    with pytest.raises(ValueError, match="q_init"):
        kinematics.solve_ik(physics, far, np.zeros(6))
