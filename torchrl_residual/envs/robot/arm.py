"""The arm as the impedance controller finds it in a compiled MuJoCo model: ids, limits and the payload.

Names are looked up exactly, then by unique ``/name`` suffix (composer prefixes an attached entity's names,
``panda/tcp``); an ``int`` is taken as the id itself. The payload is the red shape held by the hand: the
controller's dynamics model leaves out its weight (``UnmodelledEffects.unknown_block_mass``), and
:func:`payload_wrench` gives that weight as a wrench at the TCP.
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

__all__ = ["resolve_id", "hinge_joints", "joint_motors", "torque_limits", "payload_bodies", "payload_wrench"]


def resolve_id(model: mujoco.MjModel, objtype: mujoco.mjtObj, name: str | int, what: str) -> int:
    """Id of ``name``; if absent, of the unique name ending in ``/name``; an ``int`` is the id itself.

    Raises:
        ValueError: naming ``what``, for an id out of range or a name not found or ambiguous.
    """
    count = {
        mujoco.mjtObj.mjOBJ_JOINT: model.njnt,
        mujoco.mjtObj.mjOBJ_SITE: model.nsite,
        mujoco.mjtObj.mjOBJ_BODY: model.nbody,
        mujoco.mjtObj.mjOBJ_ACTUATOR: model.nu,
    }[objtype]
    if isinstance(name, (int, np.integer)):
        if not 0 <= int(name) < count:
            raise ValueError(f"{what}: id {int(name)} out of range [0, {count})")
        return int(name)
    idx = mujoco.mj_name2id(model, objtype, name)
    if idx >= 0:
        return idx
    hits = [i for i in range(count) if (mujoco.mj_id2name(model, objtype, i) or "").endswith("/" + name)]
    if len(hits) != 1:
        raise ValueError(f"{what}: {name!r} {'not found' if not hits else 'is ambiguous'} in the model")
    return hits[0]


def hinge_joints(model: mujoco.MjModel, joints: Sequence[str | int]) -> tuple[np.ndarray, slice, slice]:
    """``(joint ids [n], qpos slice, qvel slice)`` of hinge joints consecutive in ``qpos``/``qvel``."""
    jids = [resolve_id(model, mujoco.mjtObj.mjOBJ_JOINT, j, "joints") for j in joints]
    if any(model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE for j in jids):
        raise ValueError("joints: all must be hinge joints")
    qadr = np.array([model.jnt_qposadr[j] for j in jids])
    dadr = np.array([model.jnt_dofadr[j] for j in jids])
    n = len(jids)
    if n == 0 or np.any(np.diff(qadr) != 1) or np.any(np.diff(dadr) != 1):
        raise ValueError("joints: must be consecutive in the model's qpos/qvel (arm order)")
    q0, d0 = int(qadr[0]), int(dadr[0])
    return np.array(jids), slice(q0, q0 + n), slice(d0, d0 + n)


def joint_motors(
    model: mujoco.MjModel, joint_ids: Sequence[int], actuators: Sequence[str | int] | None = None
) -> np.ndarray:
    """Ids ``[n]`` of gear-1 torque motors on ``joint_ids``, in order (default: the one on each joint)."""
    if actuators is None:
        aids = []
        for j in joint_ids:
            hits = np.flatnonzero(
                (model.actuator_trntype == mujoco.mjtTrn.mjTRN_JOINT) & (model.actuator_trnid[:, 0] == j)
            )
            if len(hits) != 1:
                raise ValueError(
                    f"actuators: joint {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)!r} "
                    f"has {len(hits)} actuators, expected 1"
                )
            aids.append(int(hits[0]))
    else:
        aids = [resolve_id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a, "actuators") for a in actuators]
    if len(aids) != len(joint_ids):
        raise ValueError(f"actuators: expected {len(joint_ids)} (one per joint), got {len(aids)}")
    for a, j in zip(aids, joint_ids):
        if model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT or model.actuator_trnid[a, 0] != j:
            raise ValueError(
                f"actuators: {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a)!r} "
                "does not drive the matching joint"
            )
        if not np.allclose(model.actuator_gear[a], [1, 0, 0, 0, 0, 0]):
            raise ValueError("actuators: expected torque motors with gear 1")
    return np.array(aids)


def torque_limits(
    model: mujoco.MjModel, actuator_ids: np.ndarray, limits: Sequence[float] | None = None
) -> np.ndarray:
    """Symmetric torque limits ``[n]`` in N·m: ``limits`` checked, or the actuators' ``ctrlrange``."""
    n = len(actuator_ids)
    if limits is None:
        if not np.all(model.actuator_ctrllimited[actuator_ids]):
            raise ValueError("torque_limits: not given and the actuators have no ctrlrange")
        limits = np.abs(model.actuator_ctrlrange[actuator_ids]).min(axis=1)
    lim = np.asarray(limits, dtype=np.float64)
    if lim.shape != (n,) or not np.all(lim > 0):
        raise ValueError(f"torque_limits: expected {n} positive values, got {np.asarray(limits)}")
    return lim


def payload_bodies(model: mujoco.MjModel, site_id: int, block_body: str | int | None = "auto") -> tuple:
    """Body ids of the payload rigidly held at ``site_id``'s body.

    ``"auto"``: every body attached directly below the site's body; ``None``: none; else one body.
    """
    if block_body is None:
        blocks = []
    elif isinstance(block_body, str) and block_body == "auto":
        parent = model.site_bodyid[site_id]
        blocks = [b for b in range(model.nbody) if b != parent and model.body_parentid[b] == parent]
    else:
        blocks = [resolve_id(model, mujoco.mjtObj.mjOBJ_BODY, block_body, "block_body")]
    site_body = model.site_bodyid[site_id]
    for b in blocks:
        if model.body_weldid[b] != model.body_weldid[site_body]:
            raise ValueError("block_body: must be rigidly attached to the TCP site's body (no joint between)")
    return tuple(blocks)


def payload_wrench(
    model: mujoco.MjModel, site_id: int, block_ids: Sequence[int]
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """The payload's weight as a wrench at the site: ``(mass, B [6, 9], c [6], r_local [3])``.

    Its gravity torque ``J_com^T w`` (``w = -m g``, the weight held up) equals ``J^T [w; r x w]`` with ``r``
    the payload's centre of mass relative to the site, ``r = R r_local`` (rigid, ``r_local`` constant in the
    site frame). So the wrench is ``w_b = [w; -[w]x R r_local] = c + B vec(R)``, exact, with ``R`` the
    site's rotation matrix. No payload: zero mass, ``B`` and ``c``.
    """
    mass = float(sum(model.body_subtreemass[b] for b in block_ids))
    weight = -mass * np.array(model.opt.gravity, dtype=np.float64)  # [3]
    B = np.zeros((6, 9))
    c = np.concatenate([weight, np.zeros(3)])
    r_local = np.zeros(3)
    if block_ids:
        scratch = mujoco.MjData(model)
        mujoco.mj_kinematics(model, scratch)
        mujoco.mj_comPos(model, scratch)
        com = sum(model.body_subtreemass[b] * scratch.subtree_com[b] for b in block_ids) / mass
        R = scratch.site_xmat[site_id].reshape(3, 3)
        r_local = R.T @ (com - scratch.site_xpos[site_id])  # [3] in the site frame
        wx = np.array([[0, -weight[2], weight[1]], [weight[2], 0, -weight[0]], [-weight[1], weight[0], 0]])
        sel = np.zeros((3, 9))  # R r_local = sel @ vec(R)
        for i in range(3):
            sel[i, 3 * i : 3 * i + 3] = r_local
        B[3:] = -wx @ sel
    return mass, B, c, r_local
