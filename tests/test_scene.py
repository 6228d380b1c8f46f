"""Tests of the Ubongo scene: configuration, box decomposition, pocket geometry at the goal pose."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from dm_control import mjcf

from torchrl_residual.demos import GOAL_POSE as _GOAL
from torchrl_residual.envs.poses import pose_mul as _pose_mul
from torchrl_residual.envs.robot import kinematics, panda
from torchrl_residual.envs.scene import board as scene
from torchrl_residual.envs.scene.board import POLYCUBES, SceneConfig, build_arena

GOAL_POSE = _GOAL.numpy()  # [7] the inserted pose of I in T


class _World:
    """A compiled scene that places the red shape kinematically (IK of the arm) at poses of I in T."""

    def __init__(self, config: SceneConfig | None = None):
        self.config = config or SceneConfig()
        arena, self.robot, self.board = build_arena(self.config)
        self.physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
        m = self.physics.model.ptr
        self.red = [g for g in range(m.ngeom) if m.geom(g).name.startswith("panda/red_box")]
        self.walls = [
            g for g in range(m.ngeom) if m.geom(g).name.startswith(("board/blue_box", "board/green_box"))
        ]
        self.plate = m.geom("board/plate").id
        self.fingers = [m.geom(f"panda/finger_{s}").id for s in ("left", "right")]
        self.robot.set_joint_positions(self.physics, panda.HOME_QPOS)
        self.x_wt = self.board.target_pose(self.physics)
        self.x_ie = self.robot.grasp_pose(self.physics)

    def place(self, x_ti: np.ndarray) -> None:
        """Put I at ``x_ti`` (in T) through the arm's IK, then ``mj_forward``."""
        target = _pose_mul(_pose_mul(self.x_wt, x_ti), self.x_ie)
        q = kinematics.solve_ik(self.physics, target, panda.HOME_QPOS, position_tolerance=2e-6)
        self.robot.set_joint_positions(self.physics, q)

    def distance(self, geoms_a, geoms_b) -> float:
        """Smallest signed distance between two geom sets (negative: penetration)."""
        m, d = self.physics.model.ptr, self.physics.data.ptr
        fromto = np.zeros(6)
        return min(mujoco.mj_geomDistance(m, d, a, b, 0.05, fromto) for a in geoms_a for b in geoms_b)


def _shifted(dx=0.0, dy=0.0, dz=0.0, axis=(0.0, 0.0, 1.0), angle_deg=0.0) -> np.ndarray:
    quat = np.empty(4)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(axis, dtype=float), np.radians(angle_deg))
    return np.concatenate([GOAL_POSE[:3] + [dx, dy, dz], quat])


@pytest.fixture(scope="module")
def world():
    return _World()


def test_arena_physics_settings(world):
    m = world.physics.model.ptr
    assert m.opt.timestep == 0.001
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    assert m.opt.noslip_iterations == 0
    np.testing.assert_array_equal(m.geom_margin, 0.0)
    np.testing.assert_allclose(m.geom_friction[:, 0], 0.4)
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, scene.CAMERA_NAME) >= 0
    # T on the plate top at the configured board position, axis-aligned
    np.testing.assert_allclose(world.x_wt, [0.5, 0.0, 0.01, 1.0, 0.0, 0.0, 0.0], atol=1e-12)


def test_friction_is_configurable():
    w = _World(SceneConfig(friction=0.25))
    np.testing.assert_allclose(w.physics.model.ptr.geom_friction[:, 0], 0.25)


@pytest.mark.parametrize(
    "key, value",
    [
        ("cube_size", 0.0),
        ("cube_size", -0.035),
        ("clearance", -0.001),
        ("clearance", 0.02),
        ("friction", 0.0),
        ("friction", 2.5),
        ("friction", float("nan")),
        ("red_shape", "pentomino_x"),
        ("blue_shape", "nope"),
        ("green_shape", "screw_right"),  # lies inside the red footprint
        ("red_shape_mass", 0.0),
        ("grasp_height", -0.01),
        ("plate_thickness", 0.0),
        ("board_position", (0.5,)),
    ],
)
def test_config_validation_names_the_key(key, value):
    with pytest.raises(ValueError, match=key):
        SceneConfig(**{key: value})


def test_layout_validation(monkeypatch):
    # a wall set with a hole next to the red footprint is rejected, naming the missing cell
    holey = tuple(c for c in POLYCUBES["green_frame"] if c != (2, 0, 1))
    monkeypatch.setitem(POLYCUBES, "green_holey", holey)
    with pytest.raises(ValueError, match=r"red_shape.*\(2, 0, 1\)"):
        SceneConfig(green_shape="green_holey")
    monkeypatch.setitem(POLYCUBES, "blue_dup", POLYCUBES["blue_frame"] + ((1, -1, 0),))
    with pytest.raises(ValueError, match="green_shape.*overlaps"):
        SceneConfig(blue_shape="blue_dup")
    monkeypatch.setitem(POLYCUBES, "floating", ((0, 0, 1), (1, 0, 1)))
    with pytest.raises(ValueError, match="level 0"):
        SceneConfig(red_shape="floating")
    # the other two reds of the registry share the L footprint and fit the same walls
    SceneConfig(red_shape="screw_left")
    SceneConfig(red_shape="tripod")


@pytest.mark.parametrize("name", ["screw_right", "screw_left", "tripod", "blue_frame", "green_frame"])
def test_polycube_boxes_are_an_exact_union(name):
    s = 0.035
    cells = POLYCUBES[name]
    boxes = scene.polycube_boxes(cells, s)
    volume = sum(np.prod(2 * h) for _, h in boxes)
    assert volume == pytest.approx(len(cells) * s**3, rel=1e-12)
    assert len(boxes) < len(cells)  # cubes were merged
    # every cube centre lies in exactly one box, and no box centre lies outside the cubes
    centres = scene.cells_to_points(cells, s)
    inside = np.array([[np.all(np.abs(c - p) < h + 1e-12) for p, h in boxes] for c in centres])
    assert np.all(inside.sum(1) == 1)
    for p, _ in boxes:
        assert np.any(np.all(np.abs(centres - p) <= s / 2 + 1e-12, axis=1))


def test_red_shape_is_chiral_two_level_screw():
    boxes = scene.polycube_boxes(POLYCUBES["screw_right"], 0.035)
    assert len(boxes) == 2  # a 2x1x1 bar and a 1x1x2 column
    heights = sorted(2 * h[2] for _, h in boxes)
    np.testing.assert_allclose(heights, [0.035, 0.07])


def test_goal_pose_fits_with_the_configured_clearance(world):
    world.place(GOAL_POSE)
    np.testing.assert_allclose(world.robot.interest_pose(world.physics), world.x_wt, atol=1e-5)
    c = world.config.clearance
    assert world.distance(world.red, world.walls) == pytest.approx(c, abs=1e-4)  # no penetration
    assert world.distance(world.red, [world.plate]) == pytest.approx(0.0, abs=1e-5)  # resting on the plate
    assert world.distance(world.fingers, world.walls) > 1e-3  # the closed fingers stay above the walls
    # no contact with penetration anywhere in the scene
    d = world.physics.data.ptr
    assert all(d.contact[i].dist > -1e-5 for i in range(d.ncon))


@pytest.mark.parametrize("direction", [(1, 0), (-1, 0), (0, 1), (0, -1)])
def test_lateral_gap_on_every_side_equals_clearance(world, direction):
    c = world.config.clearance
    dx, dy = np.array(direction, dtype=float)
    world.place(_shifted(dx * (c - 1e-4), dy * (c - 1e-4)))
    assert world.distance(world.red, world.walls) > 0.0  # still free 0.1 mm before the wall
    world.place(_shifted(dx * (c + 1e-4), dy * (c + 1e-4)))
    assert world.distance(world.red, world.walls) < 0.0  # touching it 0.1 mm after
    world.place(_shifted(dx * 0.002, dy * 0.002))
    assert world.distance(world.red, world.walls) == pytest.approx(c - 0.002, abs=1e-4)  # 2 mm: 0.5 mm deep


@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1)])
def test_small_rotations_about_every_axis_jam(world, axis):
    # lifted 5 mm off the plate so that only the walls can be hit; 3 degrees is enough on every axis
    world.place(_shifted(dz=0.005, axis=axis, angle_deg=3.0))
    assert world.distance(world.red, world.walls) < 0.0
    world.place(_shifted(dz=0.005, axis=axis, angle_deg=0.5))
    assert world.distance(world.red, world.walls) > 0.0


def test_larger_clearance_is_built():
    w = _World(SceneConfig(clearance=0.003))
    w.place(GOAL_POSE)
    assert w.distance(w.red, w.walls) == pytest.approx(0.003, abs=1e-4)
    w.place(_shifted(0.0025, 0.0))
    assert w.distance(w.red, w.walls) > 0.0
