"""Franka Emika Panda with the Franka Hand holding the red shape, as a dm_control composer entity.

The MJCF (``assets/panda.xml``) is our own, written from Franka's published modified-DH table, limits and the
identified dynamics of Gaz et al. (RA-L 2019); see the comment at its top. The red shape (the paper's
*interest object*, Sec. IV) is a rigid child body of the hand, built from
:class:`~torchrl_residual.envs.scene.board.SceneConfig`: the grasp ``X_IE`` (TCP pose in the interest frame I,
Sec. III-D) is therefore exact and fixed by the model.

Names below are entity-local; once attached to an arena, MuJoCo names are prefixed with ``"panda/"``
(:data:`PREFIX`), e.g. ``physics.model.site("panda/tcp")``. Prefer ``physics.bind(panda.tcp_site)``.
"""

from __future__ import annotations

import os

import numpy as np
from dm_control import composer, mjcf

from torchrl_residual.envs.poses import pose_inv, pose_mul, site_pose
from torchrl_residual.envs.scene.layout import RGBA, SceneConfig, geom_friction, polycube_boxes

__all__ = [
    "MODEL_XML",
    "PREFIX",
    "JOINT_NAMES",
    "ACTUATOR_NAMES",
    "BODY_NAMES",
    "BASE_BODY",
    "TCP_SITE",
    "FLANGE_SITE",
    "INTEREST_SITE",
    "RED_SHAPE_BODY",
    "HOME_QPOS",
    "TORQUE_LIMITS",
    "JOINT_POSITION_LOWER",
    "JOINT_POSITION_UPPER",
    "JOINT_VELOCITY_LIMITS",
    "DH_A",
    "DH_D",
    "DH_ALPHA",
    "FLANGE_D",
    "TCP_OFFSET",
    "HAND_YAW",
    "HAND_MASS",
    "GRASP_QUAT",
    "Panda",
    "grasp_pose_from_config",
]

MODEL_XML = os.path.join(os.path.dirname(__file__), "assets", "panda.xml")
PREFIX = "panda/"

JOINT_NAMES = tuple(f"joint{i}" for i in range(1, 8))
ACTUATOR_NAMES = tuple(f"actuator{i}" for i in range(1, 8))
BODY_NAMES = tuple(f"link{i}" for i in range(8)) + ("hand", "red_shape")
BASE_BODY = "link0"
TCP_SITE = "tcp"
FLANGE_SITE = "flange"
INTEREST_SITE = "interest"
RED_SHAPE_BODY = "red_shape"

# Franka "Limits for Panda" (libfranka): joint positions (rad), velocities (rad/s), torques (N m).
JOINT_POSITION_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
JOINT_POSITION_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
JOINT_VELOCITY_LIMITS = np.array([2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100])
TORQUE_LIMITS = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])

# Franka's modified (Craig) DH table: a_{i-1}, d_i, alpha_{i-1} for joints 1..7, then the flange.
DH_A = np.array([0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088])
DH_D = np.array([0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0])
DH_ALPHA = np.array([0.0, -np.pi / 2, np.pi / 2, np.pi / 2, -np.pi / 2, np.pi / 2, np.pi / 2])
FLANGE_D = 0.107
HAND_YAW = -np.pi / 4  # flange -> hand rotation about z
TCP_OFFSET = 0.1034  # flange -> TCP along z
HAND_MASS = 0.73

#: Orientation of the TCP in I (w, x, y, z): 180 deg about I's x, i.e. TCP z = -I z (approach from above), TCP
#: x = I x, TCP y (the fingers' closing direction) = -I y. With the hand pointing down and joint 7 near pi/4
#: (the hand's -45 deg mounting undone), I is then aligned with the world and with T.
GRASP_QUAT = np.array([0.0, 1.0, 0.0, 0.0])

#: A comfortable configuration with the hand pointing down and I (the red shape) 15 cm straight above its goal
#: in the default scene: :func:`torchrl_residual.envs.robot.kinematics.solve_ik` from (0, 0, 0, -2, 0, 2,
#: pi/4), rounded to 1e-4 rad (checked in tests/test_panda_model.py).
HOME_QPOS = np.array([0.0332, 0.0731, 0.0324, -2.2193, -0.0032, 2.2924, 0.8530])


def grasp_pose_from_config(config: SceneConfig) -> np.ndarray:
    """The designed grasp ``X_IE`` ``[7]``: TCP ``grasp_height`` above the centre of the grasped cube's top
    face."""
    i, j, k = config.grasp_cell
    s = config.cube_size
    pos = np.array([i * s, j * s, (k + 1) * s + config.grasp_height])
    return np.concatenate([pos, GRASP_QUAT])


class Panda(composer.Entity):
    """Panda arm (7 torque ``motor`` actuators), Franka Hand with closed fingers, red shape as a child body.

    Args:
        config: the scene configuration (red shape, its mass, cube size, friction, grasp height).
        frictionloss_scale: the arm joints' ``frictionloss`` is the MJCF value times this (0: none);
            :func:`~torchrl_residual.envs.scene.board.build_arena` passes
            :attr:`~torchrl_residual.envs.robot.gains.UnmodelledEffects.frictionloss_scale`.

    The red shape body :data:`RED_SHAPE_BODY` carries the interest site :data:`INTEREST_SITE` = frame I
    (origin at the centre of the bottom face of its reference cube). Its cubes are box geoms with masses
    proportional to their volumes (MuJoCo computes the body inertia from them). Fingers do not collide with it
    (parent body).
    """

    def _build(self, config: SceneConfig | None = None, frictionloss_scale: float = 1.0) -> None:
        self.config = config = config or SceneConfig()
        root = mjcf.from_path(MODEL_XML)
        self._mjcf_root = root
        if not (isinstance(frictionloss_scale, (int, float)) and 0.0 <= frictionloss_scale < float("inf")):
            raise ValueError(f"frictionloss_scale: expected a finite number >= 0, got {frictionloss_scale!r}")
        for name in JOINT_NAMES:
            joint = root.find("joint", name)
            joint.frictionloss = joint.frictionloss * frictionloss_scale
        mu = config.friction
        for geom in root.find_all("geom"):
            geom.friction = geom_friction(mu)
        # fingers closed on one cube of the red shape
        s = config.cube_size
        for name, sign in (("finger_left", 1.0), ("finger_right", -1.0)):
            finger = root.find("geom", name)
            finger.pos = (
                0.0,
                sign * (s / 2 + finger.size[1]),
                TCP_OFFSET + config.grasp_height - 0.002 - finger.size[2],
            )
        hand = root.find("body", "hand")
        self.tcp_site = root.find("site", TCP_SITE)  # E between the closed fingers, 0.1034 m from the flange
        self._grasp = grasp_pose_from_config(config)  # X_IE
        x_he = np.array([0.0, 0.0, TCP_OFFSET, 1.0, 0.0, 0.0, 0.0])  # TCP in the hand frame
        x_hi = pose_mul(x_he, pose_inv(self._grasp))  # X_HI = X_HE X_EI
        red = hand.add("body", name=RED_SHAPE_BODY, pos=x_hi[:3], quat=x_hi[3:])
        boxes = polycube_boxes(config.red_cells, s)
        volumes = np.array([np.prod(2 * half) for _, half in boxes])
        for n, ((pos, half), vol) in enumerate(zip(boxes, volumes)):
            red.add(
                "geom",
                name=f"red_box{n}",
                type="box",
                pos=pos,
                size=half,
                mass=config.red_shape_mass * vol / volumes.sum(),
                rgba=RGBA["red"],
                contype=1,
                conaffinity=1,
                condim=3,
                margin=0.0,
                friction=geom_friction(mu),
            )
        self.interest_site = red.add(  # the interest frame I on the red shape
            "site", name=INTEREST_SITE, pos=(0.0, 0.0, 0.0), size=(0.004,), rgba=(1, 1, 0, 1), group=3
        )
        self.red_shape_body = red
        self.joints = tuple(root.find("joint", n) for n in JOINT_NAMES)  # the 7 arm hinges, arm order
        self.actuators = tuple(root.find("actuator", n) for n in ACTUATOR_NAMES)  # torque motors
        self.base_body = root.find("body", BASE_BODY)

    @property
    def mjcf_model(self) -> mjcf.RootElement:
        return self._mjcf_root

    def red_shape_mass(self, physics) -> float:
        """Mass of the red shape as compiled (kg)."""
        return float(physics.bind(self.red_shape_body).mass)

    def grasp_pose(self, physics) -> np.ndarray:
        """The grasp ``X_IE`` ``[7]`` (TCP pose in I) as realised by the compiled model.

        The quaternion's sign is canonical: its first component above 1e-9 in magnitude is positive (so the
        default grasp reads exactly :data:`GRASP_QUAT`).
        """
        pose = pose_mul(pose_inv(self.interest_pose(physics)), self.tcp_pose(physics))
        lead = pose[3:][np.abs(pose[3:]) > 1e-9][0]
        if lead < 0:
            pose[3:] = -pose[3:]
        return pose

    def tcp_pose(self, physics) -> np.ndarray:
        """World pose of the TCP ``[7]``."""
        return site_pose(physics, self.tcp_site)

    def interest_pose(self, physics) -> np.ndarray:
        """World pose of the interest frame I ``[7]``."""
        return site_pose(physics, self.interest_site)

    def set_joint_positions(self, physics, qpos: np.ndarray) -> None:
        """Write arm joint positions (zero velocities) and recompute kinematics (``mj_forward``)."""
        qpos = np.asarray(qpos, dtype=np.float64)
        if qpos.shape != (7,) or not np.isfinite(qpos).all():
            raise ValueError(f"qpos: expected 7 finite joint positions, got shape {qpos.shape}")
        physics.bind(self.joints).qpos = qpos
        physics.bind(self.joints).qvel = 0.0
        physics.forward()
