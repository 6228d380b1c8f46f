"""Scene evidence (issue "Simulated Panda block insertion").

Under the stiff impedance controller the red shape goes into the pocket when it is 1 mm off and 2 degrees
rotated (within the 1.5 mm clearance per side), and jams on the rim when it is 4 mm off. A straight descent
from just above the pocket, about 0.3 s of CPU per case.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch
from dm_control import mjcf

from torchrl_residual import geometry as geo
from torchrl_residual.envs.robot import panda as P
from torchrl_residual.envs.robot.controller import CartesianImpedanceController, ImpedanceGains
from torchrl_residual.envs.robot.kinematics import solve_ik
from torchrl_residual.envs.scene.board import SceneConfig, build_arena

WALL_TOP = 2 * SceneConfig().cube_size  # the pocket's walls are two cubes high (0.07 m)


@pytest.fixture(scope="module")
def scene():
    arena, panda, board = build_arena()
    return mjcf.Physics.from_mjcf_model(arena.mjcf_model), panda, board


def _t(x):
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


def descend(scene, dx, yaw_deg, start_height=WALL_TOP + 0.01, press=0.003, descent_s=1.0, hold_s=0.7):
    """Place I at ``(dx, 0, start_height)`` in T rotated ``yaw_deg`` about z (IK), then move the set-point
    straight down at 10 Hz to ``press`` below the goal and hold. Returns the final pose of I in T ``[7]``."""
    base, panda, board = scene
    physics = base.copy(share_model=False)
    physics.data.qpos[:7] = P.HOME_QPOS
    physics.forward()
    m, d = physics.model.ptr, physics.data.ptr
    x_wt = _t(board.target_pose(physics))
    x_ie = _t(panda.grasp_pose(physics))
    half = np.radians(yaw_deg) / 2

    def tcp_for(z):  # X_WE = X_WT X_TI X_IE
        x_ti = _t([dx, 0.0, z, np.cos(half), 0.0, 0.0, np.sin(half)])
        return geo.pose_compose(geo.pose_compose(x_wt, x_ti), x_ie).numpy()

    q = solve_ik(physics, tcp_for(start_height), P.HOME_QPOS)
    d.qpos[:7] = q
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
    ctrl = CartesianImpedanceController(m, d, ImpedanceGains.high(), site=P.TCP_SITE, joints=P.JOINT_NAMES)
    ctrl.reset(q, tcp_for(start_height))
    steps = int(descent_s * 10)
    for k in range(steps + int(hold_s * 10)):
        ctrl.set_target(tcp_for(start_height + (-press - start_height) * min(1.0, (k + 1) / steps)))
        for _ in range(100):
            ctrl.compute(write_ctrl=True)
            mujoco.mj_step2(m, d)
            mujoco.mj_step1(m, d)
    return geo.pose_compose(geo.pose_invert(x_wt), _t(panda.interest_pose(physics))).numpy()


def test_aligned_within_clearance_goes_in(scene):
    x_ti = descend(scene, dx=0.001, yaw_deg=2.0)
    # measured: I at (0.72, -0.33, 0.05) mm in T, 2.04 deg
    assert x_ti[2] < 0.002  # down on the plate
    assert np.linalg.norm(x_ti[:2]) < 0.003
    angle = np.degrees(geo.quat_angle(_t(x_ti[3:]), _t([1.0, 0.0, 0.0, 0.0])).item())
    assert angle < 5.0  # the paper's success: within 5 mm and 5 degrees


def test_offset_beyond_clearance_jams_on_the_rim(scene):
    x_ti = descend(scene, dx=0.004, yaw_deg=0.0)
    # measured: I at (3.99, 0.04, 69.3) mm in T: resting on the wall top
    assert x_ti[2] > WALL_TOP - 0.005
    assert x_ti[0] > 0.003  # not pushed in sideways
