"""Panda kinematics: DH forward kinematics, a pytorch-kinematics chain of our MJCF, DLS inverse kinematics.

* :func:`dh_forward_kinematics` -- batched torch FK from Franka's modified-DH table (the ground truth the
  MJCF is tested against).
* :func:`build_chain` -- a float64 :class:`pytorch_kinematics.SerialChain` from the *compiled* MuJoCo model,
  rooted at the robot base body (so free bodies elsewhere in the scene are ignored), built in float64 (its
  offsets equal MuJoCo's; pytorch-kinematics' own MJCF builder rounds them to float32), with the mujoco-4 /
  numpy-2 ``JOINT_TYPE_MAP`` workaround. Poses and Jacobians are in the base frame.
* :func:`export_chain` -- the chain's fixed parts as arrays (:class:`ChainArrays`), for the native control
  loop, which evaluates the pose and the Jacobian from them at every tick.
* :func:`solve_ik` -- damped least squares on ``mj_jacSite`` with joint-limit clamping and a weak pull
  towards the initial configuration in the null space; used by the env's reset to place the red shape in the
  start region.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytorch_kinematics as pk
import pytorch_kinematics.mjcf as pk_mjcf
import torch
from pytorch_kinematics import frame as pk_frame
from pytorch_kinematics import transforms as pkt

from torchrl_residual.envs.robot import panda as _panda

__all__ = [
    "dh_forward_kinematics",
    "build_chain",
    "ChainArrays",
    "export_chain",
    "solve_ik",
    "IKResult",
    "IKConvergenceError",
    "resolve_name",
]

# pytorch-kinematics 0.10 keys JOINT_TYPE_MAP by mujoco.mjtJoint members and looks it up with a numpy int32
# (``joint.type[0]``), which fails with mujoco 4 / numpy 2 (``KeyError: np.int32(3)``). Re-key it by int.
pk_mjcf.JOINT_TYPE_MAP = {int(k): v for k, v in pk_mjcf.JOINT_TYPE_MAP.items()}


def _mdh(alpha: float, a: float, theta: torch.Tensor, d: float) -> torch.Tensor:
    """Modified-DH link transform ``RotX(alpha) TransX(a) RotZ(theta) TransZ(d)``, ``[*B, 4, 4]``."""
    ct, st = torch.cos(theta), torch.sin(theta)  # [*B]
    ca, sa = float(np.cos(alpha)), float(np.sin(alpha))
    zero, one = torch.zeros_like(theta), torch.ones_like(theta)
    rows = [
        [ct, -st, zero, a * one],
        [st * ca, ct * ca, -sa * one, -sa * d * one],
        [st * sa, ct * sa, ca * one, ca * d * one],
        [zero, zero, zero, one],
    ]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def dh_forward_kinematics(q: torch.Tensor, frame: str = "tcp") -> torch.Tensor:
    """Forward kinematics from Franka's modified-DH table, in the base frame. ``q [*B, 7]`` -> ``[*B, 4, 4]``.

    Args:
        q: joint positions (rad).
        frame: ``"flange"`` (``d = 0.107`` after joint 7) or ``"tcp"`` (flange, hand rotated -45 deg about
            z, then 0.1034 m along z).
    """
    if frame not in ("flange", "tcp"):
        raise ValueError(f"frame: expected 'flange' or 'tcp', got {frame!r}")
    q = torch.as_tensor(q)
    if q.shape[-1:] != (7,):
        raise ValueError(f"q: expected joint positions of shape [..., 7], got {tuple(q.shape)}")
    eye = torch.eye(4, dtype=q.dtype, device=q.device).expand(*q.shape[:-1], 4, 4)
    t = eye
    for i in range(7):
        t = t @ _mdh(_panda.DH_ALPHA[i], _panda.DH_A[i], q[..., i], _panda.DH_D[i])  # [*B, 4, 4]
    zero = torch.zeros_like(q[..., 0])
    t = t @ _mdh(0.0, 0.0, zero, _panda.FLANGE_D)
    if frame == "tcp":
        t = t @ _mdh(0.0, 0.0, zero + _panda.HAND_YAW, _panda.TCP_OFFSET)
    return t


# ----------------------------------------------------------------------------------------------------
def _raw_model(physics_or_model) -> mujoco.MjModel:
    if isinstance(physics_or_model, mujoco.MjModel):
        return physics_or_model
    model = getattr(physics_or_model, "model", None)
    ptr = getattr(model, "ptr", None)
    if isinstance(ptr, mujoco.MjModel):
        return ptr
    raise ValueError(
        "physics_or_model: expected a dm_control Physics or a mujoco.MjModel, got "
        f"{type(physics_or_model).__name__}"
    )


def resolve_name(model: mujoco.MjModel, objtype: mujoco.mjtObj, name: str) -> int:
    """Id of ``name`` in the compiled model, trying the entity-local name and ``"panda/" + name``."""
    for candidate in (name, _panda.PREFIX + name):
        idx = mujoco.mj_name2id(model, objtype, candidate)
        if idx >= 0:
            return idx
    raise ValueError(
        f"name {name!r}: no such {objtype.name.removeprefix('mjOBJ_').lower()} in the model "
        f"(also tried {_panda.PREFIX + name!r})"
    )


def build_chain(
    physics_or_model, end_site: str = _panda.TCP_SITE, base_body: str = _panda.BASE_BODY
) -> pk.SerialChain:
    """A float64 pytorch-kinematics ``SerialChain`` from ``base_body`` to ``end_site``.

    Built from the compiled model (no XML reload, no mesh paths), starting at the robot base body, so other
    bodies of the scene (free joints, the board) are not visited. Poses and Jacobians are expressed in the
    base frame (the world frame in :func:`~torchrl_residual.envs.scene.board.build_arena`, where the base
    sits at the origin).

    Args:
        physics_or_model: a dm_control ``Physics`` or a ``mujoco.MjModel``.
        end_site: the end frame, a site name (entity-local or compiled, e.g. ``"tcp"`` or ``"panda/tcp"``).
        base_body: the root body of the chain.
    """
    model = _raw_model(physics_or_model)
    root = model.body(resolve_name(model, mujoco.mjtObj.mjOBJ_BODY, base_body))
    end_name = model.site(resolve_name(model, mujoco.mjtObj.mjOBJ_SITE, end_site)).name
    f64 = torch.float64
    root_frame = pk_frame.Frame(
        root.name,
        link=pk_frame.Link(root.name, offset=pkt.Transform3d(dtype=f64)),
        joint=pk_frame.Joint(dtype=f64),
    )
    _add_children(model, root_frame, root)
    return pk.SerialChain(pk.Chain(root_frame, dtype=f64), end_name, dtype=f64)


def _add_children(model: mujoco.MjModel, parent_frame, parent_body) -> None:
    """pytorch-kinematics' MJCF recursion (``mjcf._build_chain_recurse``) in float64: the child bodies (one
    hinge or none each) and the sites of ``parent_body`` as frames below ``parent_frame``. pytorch-kinematics'
    own builds its offsets in float32, which moves the TCP by about 2e-8 m; the chain must agree with MuJoCo
    to 1e-9."""
    f64 = torch.float64
    for body_id in range(model.nbody):
        body = model.body(body_id)
        if body.parentid != parent_body.id or body_id == parent_body.id:
            continue
        if body.jntnum > 1:
            raise ValueError(
                f"chain: body {body.name!r} has {int(body.jntnum)} joints; one or none supported"
            )
        if body.jntnum == 1:
            jnt = model.joint(body.jntadr[0])
            joint = pk_frame.Joint(
                jnt.name, offset=pkt.Transform3d(pos=jnt.pos, dtype=f64), axis=jnt.axis,
                joint_type=pk_mjcf.JOINT_TYPE_MAP[int(jnt.type[0])], limits=(jnt.range[0], jnt.range[1]),
                dtype=f64,
            )  # fmt: skip
        else:
            joint = pk_frame.Joint(body.name + "_fixed_joint", dtype=f64)
        link = pk_frame.Link(body.name, offset=pkt.Transform3d(rot=body.quat, pos=body.pos, dtype=f64))
        child = pk_frame.Frame(name=body.name, link=link, joint=joint)
        parent_frame.children = [*parent_frame.children, child]
        _add_children(model, child, body)
    for site_id in range(model.nsite):
        site = model.site(site_id)
        if site.bodyid == parent_body.id:
            link = pk_frame.Link(site.name, offset=pkt.Transform3d(rot=site.quat, pos=site.pos, dtype=f64))
            child = pk_frame.Frame(name=site.name, link=link, joint=pk_frame.Joint(dtype=f64))
            parent_frame.children = [*parent_frame.children, child]


@dataclasses.dataclass(frozen=True)
class ChainArrays:
    r"""A serial chain's fixed parts, root to end frame, as the native loop reads them.

    Forward kinematics from the chain's root: :math:`T(q) = \prod_f S_f\, \mathrm{Rot}(a_f, q_{j(f)})`,
    the rotation only for revolute frames (pytorch-kinematics' own composition: a frame's local transform
    is its link offset times its joint offset times the joint's motion).

    Attributes:
        static: ``[F, 4, 4]`` each frame's fixed transform from its parent, before its joint: ``S_f``.
        axis: ``[F, 3]`` the frame's joint axis in the frame (unit).
        revolute: ``[F]`` int32, 1 where the frame's joint is revolute, 0 where it is fixed.
    """

    static: np.ndarray
    axis: np.ndarray
    revolute: np.ndarray


def export_chain(chain: pk.SerialChain) -> ChainArrays:
    """The fixed transforms and joint axes of a pytorch-kinematics ``SerialChain`` (float64), root to end.

    Raises:
        ValueError: a joint that is neither revolute nor fixed (the controller's chain has hinges only).
    """
    eye = torch.eye(4, dtype=torch.float64)
    static, axis, revolute = [], [], []
    for name in chain.get_frame_names(exclude_fixed=False):
        frame = chain.find_frame(name)
        kind = frame.joint.joint_type
        if kind not in ("fixed", "revolute"):
            raise ValueError(
                f"chain: frame {name!r} has a {kind} joint; only revolute and fixed are supported"
            )
        link = eye if frame.link.offset is None else frame.link.offset.get_matrix()[0].to(torch.float64)
        joint = eye if frame.joint.offset is None else frame.joint.offset.get_matrix()[0].to(torch.float64)
        static.append((link @ joint).numpy())
        axis.append(frame.joint.axis.to(torch.float64).numpy())  # pytorch-kinematics' Joint normalises it
        revolute.append(1 if kind == "revolute" else 0)
    return ChainArrays(np.stack(static), np.stack(axis), np.asarray(revolute, dtype=np.int32))


# ----------------------------------------------------------------------------------------------------
class IKConvergenceError(RuntimeError):
    """Raised by :func:`solve_ik` when the pose error stays above the tolerance."""


@dataclasses.dataclass(frozen=True)
class IKResult:
    qpos: np.ndarray  # [7]
    position_error: float  # m
    rotation_error: float  # rad
    iterations: int
    converged: bool


def _site_error(data: mujoco.MjData, site: int, target: np.ndarray) -> np.ndarray:
    """World-frame 6-D error ``[p_target - p; log(q_target q^-1)]`` of a site."""
    err = np.empty(6)
    err[:3] = target[:3] - data.site_xpos[site]
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, data.site_xmat[site])
    r = np.empty(3)
    mujoco.mju_subQuat(r, target[3:], quat)  # quat * exp(r) = target, r in the site frame
    err[3:] = data.site_xmat[site].reshape(3, 3) @ r
    return err


def solve_ik(
    physics,
    target_pose_world: np.ndarray,
    q_init: np.ndarray,
    site: str = _panda.TCP_SITE,
    *,
    position_tolerance: float = 1e-5,
    rotation_tolerance: float = 1e-4,
    max_iterations: int = 200,
    damping: float = 1e-4,
    max_step: float = 0.2,
    posture_gain: float = 0.05,
    raise_on_failure: bool = True,
    return_info: bool = False,
):
    """Joint positions that put ``site`` at ``target_pose_world``: damped least squares on ``mj_jacSite``.

    Iterates ``dq = J^T (J J^T + damping I)^{-1} e + (I - J^+ J) k (q_init - q)`` on a scratch ``MjData`` (the
    physics state is not touched), clamps every iterate to the Franka joint limits, and caps the step at
    ``max_step`` rad. Joints other than the 7 arm joints keep their current values.

    Args:
        physics: a dm_control ``Physics`` of a model containing the Panda.
        target_pose_world: ``[7]`` desired world pose ``[x, y, z, qw, qx, qy, qz]`` of the site.
        q_init: ``[7]`` initial arm configuration (also the null-space posture).
        site: the site to place (default the TCP).
        position_tolerance, rotation_tolerance: convergence thresholds (m, rad).
        raise_on_failure: raise :class:`IKConvergenceError` if not converged (else return the best iterate).
        return_info: return an :class:`IKResult` instead of the bare ``qpos [7]``.
    """
    target = np.asarray(target_pose_world, dtype=np.float64)
    if target.shape != (7,) or not np.isfinite(target).all():
        raise ValueError(f"target_pose_world: expected a finite pose of shape [7], got {target.shape}")
    qn = np.linalg.norm(target[3:])
    if abs(qn - 1.0) > 1e-3:
        raise ValueError(f"target_pose_world: quaternion norm is {qn:.4g}, expected 1")
    target = np.concatenate([target[:3], target[3:] / qn])
    q = np.asarray(q_init, dtype=np.float64).copy()
    if q.shape != (7,) or not np.isfinite(q).all():
        raise ValueError(f"q_init: expected 7 finite joint positions, got shape {q.shape}")
    model = _raw_model(physics)
    site_id = resolve_name(model, mujoco.mjtObj.mjOBJ_SITE, site)
    joint_ids = [resolve_name(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in _panda.JOINT_NAMES]
    qadr = model.jnt_qposadr[joint_ids]
    dadr = model.jnt_dofadr[joint_ids]
    lo, hi = _panda.JOINT_POSITION_LOWER, _panda.JOINT_POSITION_UPPER
    q_rest = np.clip(q, lo, hi)
    q = q_rest.copy()
    data = mujoco.MjData(model)
    data.qpos[:] = physics.data.ptr.qpos if hasattr(physics, "data") else model.qpos0
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    best = (np.inf, q.copy(), np.inf, np.inf)
    iterations = 0
    for iterations in range(1, max_iterations + 1):  # noqa: B007 (reported in the result)
        data.qpos[qadr] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        err = _site_error(data, site_id, target)  # [6]
        pos_err, rot_err = float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:]))
        score = pos_err + 0.1 * rot_err
        if score < best[0]:
            best = (score, q.copy(), pos_err, rot_err)
        if pos_err < position_tolerance and rot_err < rotation_tolerance:
            break
        mujoco.mj_jacSite(model, data, jacp, jacr, site_id)
        jac = np.concatenate([jacp[:, dadr], jacr[:, dadr]])  # [6, 7]
        jjt = jac @ jac.T + damping * np.eye(6)
        dq = jac.T @ np.linalg.solve(jjt, err)  # [7]
        null = np.eye(7) - np.linalg.pinv(jac) @ jac  # exact null-space projector
        dq += null @ (posture_gain * (q_rest - q))
        norm = np.abs(dq).max()
        if norm > max_step:
            dq *= max_step / norm
        q = np.clip(q + dq, lo, hi)
    _, q_best, pos_err, rot_err = best
    converged = pos_err < position_tolerance and rot_err < rotation_tolerance
    if not converged and raise_on_failure:
        raise IKConvergenceError(
            f"solve_ik: no convergence after {iterations} iterations (position error {pos_err * 1e3:.3g} mm, "
            f"rotation error {np.degrees(rot_err):.3g} deg) for "
            f"target_pose_world={np.round(target, 4).tolist()}"
        )
    if return_info:
        return IKResult(q_best, pos_err, rot_err, iterations, converged)
    return q_best
