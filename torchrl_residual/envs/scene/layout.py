"""The layout of the Ubongo-3D-like insertion scene (paper Sec. IV): :class:`SceneConfig` and the polycubes.

The red shape (the paper's *interest object* I) is a non-symmetric 3-D polycube of ``cube_size`` cubes held
rigidly by the Franka Hand (:mod:`torchrl_residual.envs.robot.panda`). The blue and green shapes (the *target
object*, T is fixed to the blue one) are 2-cube-high polycubes glued to a black base plate
(:class:`~torchrl_residual.envs.scene.board.UbongoBoard`). Together they form a pocket in which the red shape
fits with ``clearance`` per side: once inserted, the red shape rests on the plate and is boxed in laterally
on all sides, so rotations about every axis matter (Sec. I: "not invariant to rotations around all axes",
tolerance about 3 mm).

Grid convention. Polycube cells are integer triples ``(i, j, k)``. A red-shape cell is given in the interest
frame I: cell ``(i, j, k)`` is the cube centred at ``(i s, j s, (k + 1/2) s)``, so the reference cube ``(0, 0,
0)`` has the centre of its bottom face at the origin of I (``docs/design.md``). Blue and green cells are given
in the same grid expressed in T; with the red shape inserted I = T (the goal pose
:data:`torchrl_residual.demos.GOAL_POSE` is the identity).

Clearance. The pocket is the lateral Minkowski dilation of the red shape's footprint by ``clearance``: every
blue or green face that looks at a footprint column is pulled back by ``clearance`` (corners included), while
the red shape keeps its exact cube size. Every shape is a union of box geoms (cells merged into maximal
boxes), which is what MuJoCo collides exactly (meshes would be convex-hulled).

This module holds no MuJoCo model; :mod:`torchrl_residual.envs.robot.panda` and
:mod:`torchrl_residual.envs.scene.board` build the entities from it.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Iterable, Sequence

import numpy as np

__all__ = [
    "POLYCUBES",
    "RGBA",
    "SceneConfig",
    "cells_to_points",
    "geom_friction",
    "mirrored",
    "polycube_boxes",
    "wall_boxes",
]

Cell = tuple[int, int, int]

_LEVELS = (0, 1)

#: Small registry of polycubes. Red shapes are in I's grid (lowest level k = 0); blue/green shapes in T's
#: grid.
POLYCUBES: dict[str, tuple[Cell, ...]] = {
    # chiral "screw" tetracubes (right- and left-handed), footprint an L-tromino, one cube on the second level
    "screw_right": ((0, 0, 0), (1, 0, 0), (1, 1, 0), (1, 1, 1)),
    "screw_left": ((0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 0, 1)),
    # "tripod" (branch) tetracube on the same footprint, the second-level cube over the corner
    "tripod": ((0, 0, 0), (1, 0, 0), (1, 1, 0), (1, 0, 1)),
    # walls around the L footprint {(0,0), (1,0), (1,1)}, 2 cubes high; together they fill the 4 x 4 ring
    "blue_frame": tuple(
        (i, j, k)
        for k in _LEVELS
        for (i, j) in ((-1, -1), (-1, 0), (-1, 1), (-1, 2), (0, -1), (0, 1), (0, 2))
    ),
    "green_frame": tuple(
        (i, j, k) for k in _LEVELS for (i, j) in ((1, -1), (2, -1), (2, 0), (2, 1), (2, 2), (1, 2))
    ),
    # a straight bar of 4 cubes with a handle on the second one (a pentacube): the longest footprint, so
    # the smallest yaw tolerance, about 1 degree at 1.5 mm clearance
    "bar": ((0, 0, 0), (1, 0, 0), (2, 0, 0), (3, 0, 0), (1, 0, 1)),
    # walls around the bar's footprint {(0..3, 0)}, 2 cubes high: the row below and the left end, the row
    # above and the right end
    "bar_frame_blue": tuple(
        (i, j, k) for k in _LEVELS for (i, j) in [(i, -1) for i in range(-1, 5)] + [(-1, 0)]
    ),
    "bar_frame_green": tuple(
        (i, j, k) for k in _LEVELS for (i, j) in [(i, 1) for i in range(-1, 5)] + [(4, 0)]
    ),
}


def mirrored(cells: Iterable[Cell]) -> tuple[Cell, ...]:
    """The mirror image of a polycube in the x-z plane, ``(i, j, k) -> (i, -j, k)`` (the other chirality)."""
    return tuple((i, -j, k) for i, j, k in cells)


#: The screw and its pocket mirrored in the x-z plane: the left-handed screw, whose L footprint the
#: right-handed one enters only turned by 90 degrees.
POLYCUBES.update(
    {
        f"{name}_mirrored": mirrored(POLYCUBES[name])
        for name in ("screw_right", "blue_frame", "green_frame")
    }
)


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Geometry, materials and placement of the insertion scene. All lengths in metres.

    Attributes:
        cube_size: edge of one polycube cube (Ubongo 3D uses about 3.5 cm).
        clearance: lateral gap per side between the inserted red shape and the pocket walls (the paper's
            "tolerance of approximately 3 mm" is the total, i.e. 1.5 mm per side).
        friction: sliding friction coefficient of every geom (MuJoCo's default 1.0 is too high for plastic or
            wooden cubes); torsional/rolling friction stay small.
        red_shape, blue_shape, green_shape: names in :data:`POLYCUBES`.
        red_shape_mass: mass of the red shape (kg), spread uniformly over its cubes.
        grasp_height: height of the tool centre point above the top face of the red shape's grasped cube.
        board_position: world ``(x, y)`` of T's origin (the robot base is at the world origin).
        plate_thickness: thickness of the base plate lying on the floor (its top is T's ``z``).
        plate_margin: how far the plate extends beyond the outermost cubes.
    """

    cube_size: float = 0.035
    clearance: float = 0.0015
    friction: float = 0.4
    red_shape: str = "screw_right"
    blue_shape: str = "blue_frame"
    green_shape: str = "green_frame"
    red_shape_mass: float = 0.1
    grasp_height: float = 0.01
    board_position: tuple[float, float] = (0.5, 0.0)
    plate_thickness: float = 0.01
    plate_margin: float = 0.03

    def __post_init__(self) -> None:
        for key in (
            "cube_size",
            "clearance",
            "friction",
            "red_shape_mass",
            "grasp_height",
            "plate_thickness",
            "plate_margin",
        ):
            value = getattr(self, key)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"SceneConfig.{key}: expected a finite number, got {value!r}")
        if self.cube_size <= 0:
            raise ValueError(f"SceneConfig.cube_size: must be positive, got {self.cube_size}")
        if self.clearance < 0:
            raise ValueError(f"SceneConfig.clearance: must be non-negative, got {self.clearance}")
        if self.clearance >= self.cube_size / 2:
            raise ValueError(
                f"SceneConfig.clearance: must be below half the cube size ({self.cube_size / 2}), got "
                f"{self.clearance}"
            )
        if not 0 < self.friction <= 2:
            raise ValueError(f"SceneConfig.friction: must be in (0, 2], got {self.friction}")
        if self.red_shape_mass <= 0:
            raise ValueError(f"SceneConfig.red_shape_mass: must be positive, got {self.red_shape_mass}")
        if self.grasp_height < 0:
            raise ValueError(f"SceneConfig.grasp_height: must be non-negative, got {self.grasp_height}")
        if self.plate_thickness <= 0:
            raise ValueError(f"SceneConfig.plate_thickness: must be positive, got {self.plate_thickness}")
        if self.plate_margin < 0:
            raise ValueError(f"SceneConfig.plate_margin: must be non-negative, got {self.plate_margin}")
        if len(self.board_position) != 2 or not all(math.isfinite(v) for v in self.board_position):
            raise ValueError(
                f"SceneConfig.board_position: expected finite (x, y), got {self.board_position!r}"
            )
        for key in ("red_shape", "blue_shape", "green_shape"):
            name = getattr(self, key)
            if name not in POLYCUBES:
                raise ValueError(f"SceneConfig.{key}: unknown shape {name!r}; known: {sorted(POLYCUBES)}")
        self._check_layout()

    # --- layout checks -------------------------------------------------------------------------------------
    def _check_layout(self) -> None:
        red, blue, green = (set(POLYCUBES[n]) for n in (self.red_shape, self.blue_shape, self.green_shape))
        if min(k for _, _, k in red) != 0:
            raise ValueError(
                f"SceneConfig.red_shape: {self.red_shape!r} must have its lowest cubes at level 0"
            )
        if blue & green:
            raise ValueError(
                f"SceneConfig.green_shape: {self.green_shape!r} overlaps blue_shape {self.blue_shape!r} at "
                f"{sorted(blue & green)}"
            )
        footprint = {(i, j) for i, j, _ in red}
        walls = blue | green
        in_column = sorted(c for c in walls if c[:2] in footprint)
        if in_column:
            raise ValueError(
                f"SceneConfig.blue_shape/green_shape: cubes {in_column} lie above or inside the red shape's "
                f"footprint, the red shape {self.red_shape!r} could not be inserted from above"
            )
        top = max(k for _, _, k in red)
        for (i, j), k in itertools.product(sorted(footprint), range(top + 1)):
            for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                n = (i + di, j + dj)
                if n not in footprint and (*n, k) not in walls:
                    raise ValueError(
                        f"SceneConfig.red_shape: {self.red_shape!r} is not boxed in by "
                        "blue_shape/green_shape: "
                        f"no wall cube at {(*n, k)} next to footprint cell {(i, j)}"
                    )

    # --- derived geometry ----------------------------------------------------------------------------------
    @property
    def red_cells(self) -> tuple[Cell, ...]:
        return POLYCUBES[self.red_shape]

    @property
    def grasp_cell(self) -> Cell:
        """The red cube the hand holds: the highest one (first in registry order among equals)."""
        top = max(k for _, _, k in self.red_cells)
        return next(c for c in self.red_cells if c[2] == top)

    @property
    def plate_top(self) -> float:
        """World ``z`` of the plate's top face, i.e. of T's origin."""
        return self.plate_thickness

    @property
    def target_position(self) -> np.ndarray:
        """World position of T's origin ``[3]`` (T is axis-aligned with the world)."""
        return np.array([self.board_position[0], self.board_position[1], self.plate_top])


# ----------------------------------------------------------------------------------------------------
# Polycube -> boxes
# ----------------------------------------------------------------------------------------------------
def _merge_rectangles(labels: np.ndarray) -> list[tuple[int, int, int, int, int]]:
    """Greedy decomposition of a labelled 2-D grid into maximal rectangles of equal non-zero label.

    Returns ``(label, x0, x1, y0, y1)`` with exclusive upper bounds, over grid indices ``labels[x, y]``.
    """
    used = np.zeros(labels.shape, dtype=bool)
    out = []
    nx, ny = labels.shape
    for x0, y0 in itertools.product(range(nx), range(ny)):
        lab = labels[x0, y0]
        if lab == 0 or used[x0, y0]:
            continue
        y1 = y0 + 1
        while y1 < ny and labels[x0, y1] == lab and not used[x0, y1]:
            y1 += 1
        x1 = x0 + 1
        while x1 < nx and np.all(labels[x1, y0:y1] == lab) and not used[x1, y0:y1].any():
            x1 += 1
        used[x0:x1, y0:y1] = True
        out.append((int(lab), x0, x1, y0, y1))
    return out


def _boxes_from_levels(
    rects_per_level: dict[int, list[tuple[float, float, float, float]]], cube_size: float
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Stack identical rectangles of consecutive levels into boxes ``(centre [3], half_size [3])``."""
    boxes = []
    open_: dict[tuple[float, float, float, float], tuple[int, int]] = {}
    for k in sorted(rects_per_level) + [None]:
        current = set(rects_per_level.get(k, [])) if k is not None else set()
        for rect in list(open_):
            k0, k1 = open_[rect]
            if rect in current and k == k1 + 1:
                open_[rect] = (k0, k)
                current.discard(rect)
            else:
                del open_[rect]
                x0, x1, y0, y1 = rect
                z0, z1 = k0 * cube_size, (k1 + 1) * cube_size
                boxes.append(
                    (
                        np.array([(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2]),
                        np.array([(x1 - x0) / 2, (y1 - y0) / 2, (z1 - z0) / 2]),
                    )
                )
        for rect in current:
            open_[rect] = (k, k)
    return boxes


def polycube_boxes(cells: Iterable[Cell], cube_size: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Exact union-of-boxes decomposition of a polycube (cells merged into maximal boxes).

    Cell ``(i, j, k)`` spans ``[(i-1/2) s, (i+1/2) s] x [(j-1/2) s, (j+1/2) s] x [k s, (k+1) s]``.
    Returns a list of ``(centre [3], half_size [3])`` in the polycube's own frame.
    """
    return wall_boxes(cells, footprint=(), cube_size=cube_size, clearance=0.0)


def wall_boxes(
    cells: Iterable[Cell], footprint: Iterable[tuple[int, int]], cube_size: float, clearance: float
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Boxes of a polycube with the lateral ``clearance``-dilation of a ``footprint`` (the pocket) cut away.

    The cut region is the union over footprint cells ``(i, j)`` of the squares ``[(i-1/2) s - c, (i+1/2) s +
    c] x [(j-1/2) s - c, (j+1/2) s + c]``, over all heights. It is exact: the grid is split at every cell
    boundary and every boundary shifted by ``+-c``, each piece is kept or cut, and kept pieces are merged into
    maximal boxes.
    """
    cells = sorted(set(cells))
    footprint = sorted(set(footprint))
    s, c = cube_size, clearance
    if not cells:
        return []
    xs = {(i + d) * s for i, _, _ in cells for d in (-0.5, 0.5)}
    ys = {(j + d) * s for _, j, _ in cells for d in (-0.5, 0.5)}
    if c > 0:
        xs |= {(i + d) * s + e for i, _ in footprint for d in (-0.5, 0.5) for e in (-c, c)}
        ys |= {(j + d) * s + e for _, j in footprint for d in (-0.5, 0.5) for e in (-c, c)}
    xs = np.array(sorted(xs))
    ys = np.array(sorted(ys))
    xm, ym = (xs[:-1] + xs[1:]) / 2, (ys[:-1] + ys[1:]) / 2  # piece centres
    gi = np.floor(xm / s + 0.5).astype(int)  # cell index of each piece
    gj = np.floor(ym / s + 0.5).astype(int)
    cut = np.zeros((len(xm), len(ym)), dtype=bool)
    for i, j in footprint:
        cut |= (np.abs(xm - i * s) < s / 2 + c)[:, None] & (np.abs(ym - j * s) < s / 2 + c)[None, :]
    rects_per_level: dict[int, list[tuple[float, float, float, float]]] = {}
    for k in sorted({k for _, _, k in cells}):
        level = {(i, j) for i, j, kk in cells if kk == k}
        labels = np.array([[(gi[a], gj[b]) in level for b in range(len(ym))] for a in range(len(xm))])
        labels = (labels & ~cut).astype(int)
        rects = _merge_rectangles(labels)
        rects_per_level[k] = [
            (float(xs[x0]), float(xs[x1]), float(ys[y0]), float(ys[y1])) for _, x0, x1, y0, y1 in rects
        ]
    return _boxes_from_levels(rects_per_level, s)


def cells_to_points(cells: Sequence[Cell], cube_size: float) -> np.ndarray:
    """Cube centres ``[N, 3]`` of polycube cells."""
    c = np.asarray(cells, dtype=np.float64)
    return np.stack([c[:, 0] * cube_size, c[:, 1] * cube_size, (c[:, 2] + 0.5) * cube_size], -1)


#: Colours of the shapes and the plate (RGBA).
RGBA = {
    "red": (0.85, 0.1, 0.1, 1.0),
    "blue": (0.1, 0.25, 0.85, 1.0),
    "green": (0.1, 0.65, 0.2, 1.0),
    "plate": (0.06, 0.06, 0.06, 1.0),
}


def geom_friction(mu: float) -> tuple[float, float, float]:
    """MuJoCo's geom ``friction``: sliding ``mu``, small torsional and rolling friction."""
    return (mu, 0.005, 0.0001)
