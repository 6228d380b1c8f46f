"""The insertion scene of the paper's experiment (Sec. IV) as dm_control entities: the board and the arena.

:class:`UbongoBoard` is the target object (base plate, blue and green polycubes, the target frame T) built
from a :class:`~torchrl_residual.envs.scene.layout.SceneConfig`; :func:`build_arena` composes it with the
:class:`~torchrl_residual.envs.robot.panda.Panda` holding the red shape. ``SceneConfig`` and the polycube
helpers of :mod:`torchrl_residual.envs.scene.layout` are re-exported here.
"""

from __future__ import annotations

import numpy as np
from dm_control import composer, mjcf

from torchrl_residual.envs.poses import site_pose
from torchrl_residual.envs.robot.gains import UnmodelledEffects
from torchrl_residual.envs.robot.panda import Panda
from torchrl_residual.envs.scene.layout import (
    POLYCUBES,
    RGBA,
    SceneConfig,
    cells_to_points,
    geom_friction,
    polycube_boxes,
    wall_boxes,
)

__all__ = [
    "POLYCUBES",
    "SceneConfig",
    "UbongoBoard",
    "build_arena",
    "cells_to_points",
    "polycube_boxes",
    "wall_boxes",
    "PHYSICS_TIMESTEP",
    "TARGET_SITE",
    "CAMERA_NAME",
]

PHYSICS_TIMESTEP = 0.001  # s, 1 kHz like the real Panda's control loop
TARGET_SITE = "target"  # site of the target frame T in the board entity (compiled name "board/target")
CAMERA_NAME = "front"  # fixed camera looking at the board (compiled name "front", it belongs to the arena)


class UbongoBoard(composer.Entity):
    """The target object: base plate with the blue and green polycubes fixed on it, and the target frame T.

    Bodies ``board`` (plate), ``blue_shape`` and ``green_shape`` (children of ``board``, no joints: static),
    site :data:`TARGET_SITE` = T (origin on the plate top at the inserted position of the red shape's
    reference point, axes aligned with the world, z up). The model name is ``board``, so compiled names read
    ``board/...``.
    """

    def _build(self, config: SceneConfig | None = None) -> None:
        self.config = config = config or SceneConfig()
        s, c = config.cube_size, config.clearance
        root = mjcf.RootElement(model="board")
        self._mjcf_root = root
        root.default.geom.set_attributes(
            contype=1, conaffinity=1, condim=3, margin=0.0, friction=geom_friction(config.friction)
        )
        tx, ty, tz = config.target_position
        board = root.worldbody.add("body", name="board", pos=(tx, ty, 0.0))
        footprint = {(i, j) for i, j, _ in config.red_cells}
        # plate under every cube, with a margin
        cells = (
            list(POLYCUBES[config.blue_shape]) + list(POLYCUBES[config.green_shape]) + list(config.red_cells)
        )
        lo = (
            np.array([min(i for i, _, _ in cells), min(j for _, j, _ in cells)]) * s
            - s / 2
            - config.plate_margin
        )
        hi = (
            np.array([max(i for i, _, _ in cells), max(j for _, j, _ in cells)]) * s
            + s / 2
            + config.plate_margin
        )
        centre, half = (lo + hi) / 2, (hi - lo) / 2
        board.add(
            "geom",
            name="plate",
            type="box",
            size=(half[0], half[1], config.plate_thickness / 2),
            pos=(centre[0], centre[1], config.plate_thickness / 2),
            rgba=RGBA["plate"],
        )
        self._shape_bodies = {}
        for colour, name in (("blue", config.blue_shape), ("green", config.green_shape)):
            body = board.add("body", name=f"{colour}_shape", pos=(0.0, 0.0, tz))
            for n, (pos, half_size) in enumerate(wall_boxes(POLYCUBES[name], footprint, s, c)):
                body.add(
                    "geom", name=f"{colour}_box{n}", type="box", pos=pos, size=half_size, rgba=RGBA[colour]
                )
            self._shape_bodies[colour] = body
        self.target_site = board.add(  # the target frame T
            "site", name=TARGET_SITE, pos=(0.0, 0.0, tz), size=(0.004,), rgba=(1, 1, 0, 1), group=3
        )

    @property
    def mjcf_model(self) -> mjcf.RootElement:
        return self._mjcf_root

    @property
    def blue_shape_body(self) -> mjcf.Element:
        return self._shape_bodies["blue"]

    @property
    def green_shape_body(self) -> mjcf.Element:
        return self._shape_bodies["green"]

    def target_pose(self, physics) -> np.ndarray:
        """World pose ``X_WT`` of the target frame, ``[7]`` (x, y, z, qw, qx, qy, qz)."""
        return site_pose(physics, self.target_site)


def _configure_arena(arena: composer.Arena, config: SceneConfig) -> None:
    root = arena.mjcf_model
    root.option.timestep = PHYSICS_TIMESTEP
    root.option.integrator = "implicitfast"
    root.option.cone = "pyramidal"
    root.option.noslip_iterations = 0
    # the shadow map is most of a frame's cost on a software GL: at 1024 a frame takes a third to a half
    # of 4096's time (31-47 against 92-94 ms, benchmarks/render.py) and looks the same at 320 x 240
    root.visual.quality.shadowsize = 1024
    root.visual.headlight.ambient = (0.35, 0.35, 0.35)
    root.visual.headlight.diffuse = (0.5, 0.5, 0.5)
    root.visual.map.znear = 0.005
    root.asset.add(
        "texture",
        name="floor_tex",
        type="2d",
        builtin="checker",
        rgb1=(0.55, 0.56, 0.58),
        rgb2=(0.47, 0.48, 0.50),
        width=512,
        height=512,
    )
    root.asset.add("material", name="floor_mat", texture="floor_tex", texrepeat=(8, 8), reflectance=0.0)
    root.worldbody.add(
        "geom",
        name="floor",
        type="plane",
        size=(2.0, 2.0, 0.05),
        material="floor_mat",
        contype=1,
        conaffinity=1,
        margin=0.0,
        friction=geom_friction(config.friction),
    )
    tx, ty, tz = config.target_position
    root.worldbody.add(
        "light",
        name="key_light",
        pos=(tx - 0.3, ty - 0.6, 1.6),
        dir=(0.25, 0.5, -1.0),
        diffuse=(0.6, 0.6, 0.6),
        castshadow=True,
    )
    root.worldbody.add(
        "light",
        name="fill_light",
        pos=(tx + 0.6, ty + 0.6, 1.2),
        dir=(-0.4, -0.4, -1.0),
        diffuse=(0.3, 0.3, 0.3),
        castshadow=False,
    )
    # front camera: in front of and above the board, looking at the pocket and the hand above it
    cam_pos = np.array([tx + 0.55, ty - 0.55, tz + 0.50])
    look_at = np.array([tx - 0.08, ty + 0.02, tz + 0.12])
    fwd = look_at - cam_pos
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    root.worldbody.add("camera", name=CAMERA_NAME, pos=cam_pos, xyaxes=np.concatenate([right, up]), fovy=45)


def build_arena(config: SceneConfig | None = None, effects: UnmodelledEffects | None = None):
    """Compose the scene: ``(arena, panda, board)``.

    Robot base at the world origin, board at ``config.board_position`` on the floor, physics at 1 ms with
    ``implicitfast``, pyramidal friction cones, no noslip, explicit geom friction ``config.friction`` and
    margin 0 everywhere.

    Args:
        config: the scene (default :class:`SceneConfig`).
        effects: the unmodelled effects that live in the model: the arm's joint friction, ``frictionloss``
            times :attr:`UnmodelledEffects.frictionloss_scale` (default :class:`UnmodelledEffects`).

    Examples:
        >>> from dm_control import mjcf
        >>> from torchrl_residual.envs.scene.board import build_arena
        >>> arena, panda, board = build_arena()
        >>> physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
        >>> board.target_pose(physics).tolist()  # T: on the plate top, axis-aligned with the world
        [0.5, 0.0, 0.01, 1.0, 0.0, 0.0, 0.0]
    """
    config = config or SceneConfig()
    if not isinstance(config, SceneConfig):
        raise ValueError(f"config: expected a SceneConfig, got {type(config).__name__}")
    effects = UnmodelledEffects() if effects is None else effects
    if not isinstance(effects, UnmodelledEffects):
        raise ValueError(f"effects: expected an UnmodelledEffects, got {type(effects).__name__}")
    arena = composer.Arena()
    _configure_arena(arena, config)
    panda = Panda(config=config, frictionloss_scale=effects.frictionloss_scale)
    board = UbongoBoard(config=config)
    arena.attach(panda)
    arena.attach(board)
    return arena, panda, board
