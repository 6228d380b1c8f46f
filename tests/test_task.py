"""Tests of the composer task `UbongoInsertion` and its config `UbongoEnvConfig` (paper Sec. IV-A)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from dm_control import composer

from torchrl_residual import geometry as geo
from torchrl_residual.demos import StartRegion
from torchrl_residual.envs import UbongoEnvConfig, UbongoInsertion, pose_reward
from torchrl_residual.envs.robot.gains import ImpedanceGains, UnmodelledEffects
from torchrl_residual.envs.robot.kinematics import solve_ik


def _env(seed=0, **overrides) -> composer.Environment:
    cfg = UbongoEnvConfig().replace(**overrides)
    return composer.Environment(
        UbongoInsertion(cfg),
        random_state=seed,
        strip_singleton_obs_buffer_dim=True,
        raise_exception_on_physics_error=False,
        recompile_mjcf_every_episode=False,
    )


@pytest.fixture(scope="module")
def env():
    e = _env(seed=0, max_steps=3)
    yield e
    e.close()


# ---------------------------------------------------------------- config
@pytest.mark.parametrize(
    "d, key",
    [
        ({"bogus": 1}, "bogus"),
        ({"reward": {"wp": 1.0}}, "wp"),
        ({"reward": {"w_p": -1.0}}, "w_p"),
        ({"reward": {"w_q": float("nan")}}, "w_q"),
        ({"gains": {"translational_stiffness": -5.0}}, "translational_stiffness"),
        ({"gains": "wobbly"}, "preset"),
        ({"gains": {"preset": "high", "bogus": 1}}, "bogus"),
        ({"scene": {"clearance": -0.001}}, "clearance"),
        ({"scene": {"red_shape": "no_such_shape"}}, "red_shape"),
        ({"start_region": {"half_extent": (0.01, -0.01, 0.0)}}, "half_extent"),
        ({"workspace": {"low": (0.0, 0.0, 0.5)}}, "workspace"),
        ({"workspace": {"high": (0.1, 0.1)}}, "workspace.high"),
        ({"max_steps": 0}, "max_steps"),
        ({"max_steps": 2.5}, "max_steps"),
        ({"success_position_tol": -0.001}, "success_position_tol"),
        ({"jacobian_backend": "magic"}, "jacobian_backend"),
        ({"effects": {"grasp_yaw_error_deg": float("inf")}}, "grasp_yaw_error_deg"),
        ({"effects": {"hand_force": (1.0, 2.0)}}, "hand_force"),
        ({"effects": {"hand_force": (1.0, float("nan"), 0.0)}}, "hand_force"),
    ],
)
def test_config_rejects_bad_values_naming_the_key(d, key):
    with pytest.raises(ValueError, match=key):
        UbongoEnvConfig.from_dict(d)


def test_config_from_dict_round_trip_and_presets():
    cfg = UbongoEnvConfig.from_dict(
        {
            "gains": "high",
            "reward": {"w_p": 10.0},
            "scene": {"friction": 0.3},
            "max_steps": 50,
            "workspace": {"low": [-0.1, -0.1, 0.0]},
        }
    )
    assert cfg.gains == ImpedanceGains.high()
    assert cfg.reward.w_p == 10.0 and cfg.reward.w_q == 50.0  # untouched key keeps its default
    assert cfg.scene.friction == 0.3 and cfg.scene.clearance == 0.0015
    assert cfg.workspace.low == (-0.1, -0.1, 0.0) and cfg.max_steps == 50
    assert UbongoEnvConfig.from_dict(cfg.to_dict()) == cfg
    assert UbongoEnvConfig.from_dict(None) == UbongoEnvConfig()
    assert UbongoEnvConfig().gains == ImpedanceGains.low()
    gains = UbongoEnvConfig.from_dict({"gains": {"preset": "high", "rotational_stiffness": 50.0}}).gains
    assert gains.translational_stiffness == ImpedanceGains.high().translational_stiffness
    assert gains.rotational_stiffness == (50.0, 50.0, 50.0)
    assert math.isclose(UbongoEnvConfig().success_angle_tol, math.radians(5.0))


# ---------------------------------------------------------------- reward
def test_pose_reward_matches_the_paper_form():
    angle = 0.1
    q = torch.tensor([math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0], dtype=torch.float64)
    pose = torch.cat([torch.tensor([0.01, -0.02, 0.03], dtype=torch.float64), q])
    goal = torch.tensor([0.0, 0, 0, 1, 0, 0, 0], dtype=torch.float64)
    r = pose_reward(pose, goal, w_p=100.0, w_q=50.0)
    assert r.item() == pytest.approx(-100 * 0.06 - 50 * 0.1, abs=1e-9)  # -11
    batch = torch.stack([pose, goal, -pose])  # -q is the same rotation
    r = pose_reward(batch, goal, w_p=1.0, w_q=50.0)
    assert r.shape == (3,)
    assert r.tolist() == pytest.approx([-0.06 - 5.0, 0.0, -0.06 - 5.0], abs=1e-9)


def test_pose_reward_numpy_equals_torch():
    """The NumPy path (the task's, MuJoCo's quaternion difference) against the torch one, batched."""
    gen = torch.Generator().manual_seed(0)
    poses = torch.cat(
        [
            0.1 * torch.randn(4, 5, 3, generator=gen, dtype=torch.float64),
            geo.quat_normalize(torch.randn(4, 5, 4, generator=gen, dtype=torch.float64)),
        ],
        -1,
    )  # [4, 5, 7], angles up to pi
    goal = poses[0, 0]
    expected = pose_reward(poses, goal, w_p=100.0, w_q=50.0)  # [4, 5]
    got = pose_reward(poses.numpy(), goal.numpy(), w_p=100.0, w_q=50.0)
    assert isinstance(got, np.ndarray) and got.shape == (4, 5)
    np.testing.assert_allclose(got, expected.numpy(), rtol=0, atol=1e-9)
    assert got[0, 0] == 0.0


# ---------------------------------------------------------------- reset
def test_reset_starts_in_region_and_is_seeded():
    region = StartRegion()
    starts = []
    for seed in (3, 3, 4):
        e = _env(seed=seed)
        e.reset()
        task = e.task
        true = torch.as_tensor(task.true_interest_pose)
        assert bool(region.contains(true[None])[0]), true
        starts.append(true)
        # the arm holds still there at reset: no velocity
        assert np.abs(e.physics.bind(task.panda.joints).qvel).max() == 0.0
        e.close()
    assert torch.equal(starts[0], starts[1])
    assert (starts[0][:3] - starts[2][:3]).norm() > 1e-3


def test_observed_interest_pose_goes_through_the_assumed_grasp(env):
    ts = env.reset()
    task = env.task
    true = torch.as_tensor(task.true_interest_pose)
    obs = torch.as_tensor(ts.observation["interest_pose"])
    ee = torch.as_tensor(ts.observation["ee_pose"])
    # X_TE = X_TI_true X_IE_true = X_TI_obs X_IE_assumed
    np.testing.assert_allclose(geo.pose_compose(true, torch.as_tensor(task.true_grasp)), ee, atol=1e-6)
    np.testing.assert_allclose(geo.pose_compose(obs, torch.as_tensor(task.grasp_pose)), ee, atol=1e-6)
    eff = task.config.effects
    offset = float(np.linalg.norm(eff.grasp_position_error))
    assert float((obs[:3] - true[:3]).norm()) > 0.5 * offset > 0
    angle = math.degrees(float(geo.quat_angle(obs[3:], true[3:])))
    assert angle == pytest.approx(abs(eff.grasp_yaw_error_deg), abs=1e-6)


# ---------------------------------------------------------------- actions
def test_bad_actions_raise_naming_action(env):
    env.reset()
    good = env.reset().observation["ee_pose"].copy()
    for bad in (np.full(7, np.nan), np.r_[good[:3], 0.0, 0.0, 0.0, 0.0], good[:6]):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)


def test_action_is_clipped_to_workspace_and_normalised(env):
    ts = env.reset()
    task = env.task
    cfg = task.config
    action = ts.observation["ee_pose"].copy()
    action[:3] = [5.0, -5.0, -1.0]
    action[3:] *= 3.0
    env.step(action)
    expected_t = torch.tensor(
        [cfg.workspace.high[0], cfg.workspace.low[1], cfg.workspace.low[2], *(action[3:] / 3.0)],
        dtype=torch.float64,
    )
    expected_w = geo.pose_compose(torch.as_tensor(task.target_frame), expected_t)
    target = torch.as_tensor(task.controller.target)
    np.testing.assert_allclose(target[:3], expected_w[:3], atol=1e-9)
    assert float(geo.quat_angle(target[3:], expected_w[3:])) < 1e-6


def test_hand_force_shifts_the_low_gain_pose_by_force_over_stiffness():
    # without joint friction the held TCP settles F / K_p away from its set-point, along the force in T
    force, k_p = np.array([2.0, -1.0, 0.0]), 200.0
    ends = []
    for f in (np.zeros(3), force):
        effects = UnmodelledEffects(joint_friction=False, hand_force=tuple(f))
        e = _env(seed=1, effects=effects, max_steps=30)
        hold = e.reset().observation["ee_pose"].copy()
        for _ in range(25):
            ts = e.step(hold)
        ends.append(ts.observation["ee_pose"][:3].copy())
        e.close()
    shift = ends[1] - ends[0]
    np.testing.assert_allclose(shift, force / k_p, atol=0.15 * np.linalg.norm(force) / k_p)


# ---------------------------------------------------------------- episode end
def test_step_limit_truncates_on_an_integer_counter(env):
    ts = env.reset()
    hold = ts.observation["ee_pose"].copy()
    counts = []
    for _ in range(3):
        ts = env.step(hold)
        counts.append(int(ts.observation["step_count"][0]))
    assert counts == [1, 2, 3]
    assert ts.last() and ts.discount == 1.0  # time limit: not a terminal state
    assert not ts.observation["success"][0] and not ts.observation["unstable"][0]
    assert ts.reward < 0
    # the task's per-step reward is the batched pose_reward on the true interest pose
    true = torch.as_tensor(env.task.true_interest_pose)
    goal = torch.tensor([0.0, 0, 0, 1, 0, 0, 0], dtype=torch.float64)
    assert ts.reward == pytest.approx(pose_reward(true, goal, 100.0, 50.0).item(), abs=1e-9)


def test_success_when_the_shape_is_inserted(env):
    env.reset()
    task, physics = env.task, env.physics
    goal_world = geo.pose_compose(
        torch.as_tensor(task.target_frame), torch.tensor([0.0, 0, 0, 1, 0, 0, 0]).double()
    )
    tcp_world = geo.pose_compose(goal_world, torch.as_tensor(task.true_grasp))
    joints = physics.bind(task.panda.joints)
    q = solve_ik(physics, tcp_world.numpy(), joints.qpos.copy())
    joints.qpos[:] = q
    joints.qvel[:] = 0.0
    physics.forward()
    task.controller.reset(q)
    ts = env.step(task._observe_ee_pose(physics))
    assert ts.observation["success"][0] and ts.last() and ts.discount == 0.0
    true = task.true_interest_pose
    assert np.linalg.norm(true[:3]) < 0.005
    # reward near its maximum 0: only the settling of the held shape
    assert -1.0 < ts.reward <= 0.0


def test_blow_up_ends_the_episode_as_unstable(env):
    ts = env.reset()
    hold = ts.observation["ee_pose"].copy()
    ts = env.step(hold)
    last_reward = ts.reward
    env.physics.data.qvel[:] = np.nan
    ts = env.step(hold)
    # composer stops the physics loop at the error (its observables are then not refreshed); the task knows
    assert ts.last() and env.task.unstable and not env.task.success
    assert env.task.should_terminate_episode(env.physics) and env.task.step_count == 2
    assert env.task.get_reward(env.physics) == last_reward
    assert env.task.get_discount(env.physics) == 1.0  # the task itself calls it a truncation
    ts = env.reset()  # and the env recovers
    assert not ts.observation["unstable"][0]
    assert np.isfinite(ts.observation["ee_pose"]).all()


if __name__ == "__main__":
    pytest.main([__file__, "-q"])
