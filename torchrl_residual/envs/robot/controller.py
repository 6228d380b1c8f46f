"""The paper's Cartesian impedance controller (Sec. III-A) running at 1 kHz on a MuJoCo Panda.

:class:`CartesianImpedanceController` evaluates the law of :func:`~torchrl_residual.envs.robot.impedance_law.
impedance_torque` every 1 ms tick on a MuJoCo ``MjModel``/``MjData``, in NumPy on preallocated buffers, and
filters the 10 Hz set-point every tick as franka_ros does: ``p_d <- a p_target + (1 - a) p_d`` and
``q_d <- slerp(q_d, q_target, a)`` with ``a = filter_alpha``. The torque is rate-limited
(``max_torque_rate``, 1 N·m per tick for the Panda) and clipped to the actuator limits.

Kinematics backends (:data:`BACKENDS`), where the TCP pose and the geometric Jacobian come from: a
pytorch-kinematics chain built from the MJCF (``"pytorch_kinematics"``, the default), or MuJoCo's site pose
and ``mj_jacSite`` (``"mujoco"``, the reference). The Python loop evaluates the chain with
pytorch-kinematics' own tensor code (the readable specification), the native loop from its fixed transforms
and joint axes, exported once (:func:`~torchrl_residual.envs.robot.kinematics.export_chain`). Both backends
give the same torques (1e-9).

Control loops (:data:`LOOPS`): ``"native"`` runs the whole control step (filter, law, ``ctrl``, physics step)
in one C call (:mod:`torchrl_residual.envs.robot.native`, built at first use; the Python loop if it cannot be
built), ``"python"`` the per-tick NumPy law. ``benchmarks/env_step.py`` times them;
``tests/test_native_loop.py`` checks the native loop against the Python one and both against the law
(:func:`~torchrl_residual.envs.robot.impedance_law.impedance_torque`, re-exported here with
:class:`~torchrl_residual.envs.robot.gains.ImpedanceGains` and its ``UnmodelledEffects``).
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np
import torch

from torchrl_residual.envs.poses import check_pose
from torchrl_residual.envs.robot import arm, panda
from torchrl_residual.envs.robot.gains import ImpedanceGains, UnmodelledEffects
from torchrl_residual.envs.robot.impedance_law import impedance_torque

__all__ = [
    "CartesianImpedanceController",
    "BACKENDS",
    "DEFAULT_BACKEND",
    "LOOPS",
    "DEFAULT_LOOP",
    "ImpedanceGains",
    "UnmodelledEffects",
    "impedance_torque",
]

#: Kinematics backends: ``"mujoco"`` (site pose, ``mj_jacSite``) and ``"pytorch_kinematics"`` (a chain of the
#: MJCF).
BACKENDS = ("mujoco", "pytorch_kinematics")
DEFAULT_BACKEND = "pytorch_kinematics"
#: ``"native"``: the whole control step in one C call; ``"python"``: the per-tick NumPy law.
LOOPS = ("native", "python")
DEFAULT_LOOP = "native"


class CartesianImpedanceController:
    """The paper's Cartesian impedance controller (Sec. III-A) on one MuJoCo ``MjModel``/``MjData``, at 1 kHz.

    Usage from a dm_control task: ``reset()`` at episode start (set-point and filter at the current TCP pose),
    ``set_target(pose_world)`` once per 10 Hz policy step (``before_step``), ``compute(write_ctrl=True)``
    every physics step (``before_substep``; kinematics and ``qfrc_bias`` must be current, which dm_control's
    ``legacy_step`` guarantees). Everything is in MuJoCo's world frame; poses are
    ``[x, y, z, qw, qx, qy, qz]``.

    Args:
        model, data: ``mujoco.MjModel`` / ``mujoco.MjData`` (a dm_control ``Physics``: use
            :meth:`from_physics`).
            The controller keeps views into ``data``; build a new one if the physics is recompiled.
        gains: :class:`ImpedanceGains` (default: low, franka_ros).
        effects: :class:`UnmodelledEffects` (default: all on); the controller uses ``unknown_block_mass``
            (joint friction and the grasp error belong to the model and the task).
        backend: ``"mujoco"`` (site pose and ``mj_jacSite``) or ``"pytorch_kinematics"`` (the pose and the
            Jacobian of a chain from our MJCF).
        site: the TCP site (names are looked up exactly, then by unique ``/name`` suffix).
        joints: the 7 arm hinge joints, in order, consecutive in the model.
        actuators: the 7 torque motors (gear 1) on those joints, in the same order; default: the actuator
            driving each joint. Sites, joints, actuators and bodies may be given as names or ids.
        block_body: the red shape's body, whose mass the controller does not know (with
            ``effects.unknown_block_mass``); ``"auto"``: every body attached directly below the TCP site's
            body (the payload held by the hand); ``None``: none.
        torque_limits: ``[n]`` in N·m; default the actuators' ``ctrlrange``.
        chain: a ``pytorch_kinematics.SerialChain`` (float64, root = robot base, end = ``site``) for the
            pytorch-kinematics backend; default ``torchrl_residual.envs.robot.kinematics.build_chain(model,
            site)``.
        loop: ``"native"`` (default) or ``"python"``, the implementation :meth:`run` uses; ``loop`` (the
            attribute) is the one in use: ``"python"`` when the native loop cannot be built (one warning).

    Raises:
        ValueError: unknown backend or names, joints that are not consecutive hinges, actuators that are not
            gear-1 joint motors on those joints.

    Examples:
        >>> from dm_control import mjcf
        >>> from torchrl_residual.envs.robot import panda
        >>> from torchrl_residual.envs.robot.controller import CartesianImpedanceController
        >>> from torchrl_residual.envs.scene.board import build_arena
        >>> arena, _, _ = build_arena()
        >>> physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
        >>> physics.data.qpos[:7] = panda.HOME_QPOS
        >>> physics.forward()
        >>> ctrl = CartesianImpedanceController.from_physics(physics)
        >>> target = ctrl.tcp_pose()
        >>> target[2] -= 0.01  # 1 cm down
        >>> ctrl.set_target(target)
        >>> ctrl.run(100)  # 100 ticks of 1 ms: (ticks done, torques zeroed, new MuJoCo warnings)
        (100, False, 0)
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        gains: ImpedanceGains | None = None,
        effects: UnmodelledEffects | None = None,
        *,
        backend: str = DEFAULT_BACKEND,
        site: str | None = None,
        joints: Sequence[str] | None = None,
        actuators: Sequence[str] | None = None,
        block_body: str | int | None = "auto",
        torque_limits: Sequence[float] | None = None,
        chain=None,
        loop: str = DEFAULT_LOOP,
    ):
        if backend not in BACKENDS:
            raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
        if loop not in LOOPS:
            raise ValueError(f"loop: expected one of {LOOPS}, got {loop!r}")
        gains = ImpedanceGains() if gains is None else gains
        effects = UnmodelledEffects() if effects is None else effects
        if not isinstance(gains, ImpedanceGains):
            raise ValueError(f"gains: expected an ImpedanceGains, got {type(gains).__name__}")
        if not isinstance(effects, UnmodelledEffects):
            raise ValueError(f"effects: expected an UnmodelledEffects, got {type(effects).__name__}")
        site = panda.TCP_SITE if site is None else site
        joints = panda.JOINT_NAMES if joints is None else joints
        self.model, self.data, self.gains, self.effects, self.backend = model, data, gains, effects, backend
        self.dt = float(model.opt.timestep)
        self.site_id = arm.resolve_id(model, mujoco.mjtObj.mjOBJ_SITE, site, "site")
        self.joint_ids, self._qslice, self._dslice = arm.hinge_joints(model, joints)
        self.n = n = len(self.joint_ids)
        d0 = self._dslice.start
        self.actuator_ids = arm.joint_motors(model, self.joint_ids, actuators)
        self.torque_limits = lim = arm.torque_limits(model, self.actuator_ids, torque_limits)
        self._neg_limits = -lim
        # The red shape's gravity torque the controller does not know: J_com^T (-m g), as the wrench
        # c + B vec(R) subtracted from F (see arm.payload_wrench).
        blocks = arm.payload_bodies(model, self.site_id, block_body)
        self.block_ids = blocks = blocks if effects.unknown_block_mass else ()
        self.block_mass, self._block_B, self._block_c, self.block_com_local = arm.payload_wrench(
            model, self.site_id, blocks
        )

        # Views into mjData (stable for the data's lifetime) and preallocated buffers for the hot path.
        d = data
        self._qpos, self._qvel = d.qpos[self._qslice], d.qvel[self._dslice]
        self._bias_full = d.qfrc_bias[self._dslice]
        self._xpos, self._xmat = d.site_xpos[self.site_id], d.site_xmat[self.site_id]
        aid0 = int(self.actuator_ids[0])
        self._ctrl = d.ctrl[aid0 : aid0 + n] if np.all(np.diff(self.actuator_ids) == 1) else None
        nv = model.nv
        # A = [J; I] [6 + n, n]: v = A dq = [J dq; dq] and tau = A^T [F; t] = J^T F + t in one call each.
        self._A = np.zeros((6 + n, n))
        self._A[6:] = np.eye(n)
        self._J = self._A[:6]
        self._AT, self._JT = self._A.T, self._J.T  # views, made once
        self._J_is_full = nv == n and d0 == 0
        self._Jfull = self._J if self._J_is_full else np.zeros((6, nv))  # mj_jacSite writes here
        self._jacp, self._jacr = self._Jfull[:3], self._Jfull[3:]
        self._G1 = np.concatenate([gains.stiffness(), np.full(n, gains.nullspace_stiffness)])  # [K; k_ns]
        self._G2 = np.concatenate([gains.damping(), np.full(n, gains.nullspace_damping_value)])  # [D; d_ns]
        self._rate_step = gains.max_torque_rate * self.dt
        self._neg_rate_step = -self._rate_step
        self._alpha = gains.filter_alpha
        self._reg = gains.regularization
        self._u = np.zeros(6 + n)  # [p_des - p; q_des ⊖ q; q_ns - q]
        self._err, self._perr, self._rerr, self._ens = self._u[:6], self._u[:3], self._u[3:6], self._u[6:]
        self._v = np.zeros(6 + n)  # [J dq; dq], then scaled by [D; d_ns]
        self._ft = np.zeros(6 + n)  # [F; t]
        self._F, self._t = self._ft[:6], self._ft[6:]
        self._v6, self._x6 = np.zeros(6), np.zeros(6)
        self._JJt = np.zeros((6, 6))
        self._JJt_diag = np.einsum("ii->i", self._JJt)
        self._qcur, self._rloc = np.zeros(4), np.zeros(3)
        self._tau = np.zeros(n)
        self._wb = np.zeros(6)
        self._tau_prev = np.zeros(n)
        self._q_ns = np.zeros(n)
        self._p_des, self._q_des = np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])  # filtered set-point
        self._p_tgt, self._q_tgt = np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])  # 10 Hz target
        self._a_p_tgt = np.zeros(3)
        self._chain = self.chain_arrays = None
        if backend == "pytorch_kinematics":
            self._setup_chain(chain, mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, self.site_id))
        self._jacobian = self._jacobian_mujoco if backend == "mujoco" else self._jacobian_pk
        self._warnings = d.warning.number  # [mjNWARNING] view: the counts dm_control checks per step
        self._rk4 = model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
        self._native = None
        if loop == "native":
            from torchrl_residual.envs.robot import native

            lib = native.load_library()
            if lib is not None:
                self._native = native.NativeLoop(lib, self)  # shares this controller's state buffers
        self.loop = "native" if self._native is not None else "python"
        self.reset()

    @classmethod
    def from_physics(
        cls, physics, gains: ImpedanceGains | None = None, effects: UnmodelledEffects | None = None, **kwargs
    ) -> CartesianImpedanceController:
        """Build from a dm_control ``Physics`` (uses its raw ``model.ptr`` / ``data.ptr``)."""
        return cls(physics.model.ptr, physics.data.ptr, gains, effects, **kwargs)

    # ---------------------------------------------------------------- Jacobians
    def _setup_chain(self, chain, site: str):
        from torchrl_residual.envs.robot.kinematics import build_chain, export_chain

        if chain is None:
            chain = build_chain(self.model, end_site=site)
        self._chain = chain.to(dtype=torch.float64)
        if len(self._chain.get_joint_parameter_names()) != self.n:
            raise ValueError(
                f"chain: expected {self.n} joints, got {self._chain.get_joint_parameter_names()}"
            )
        self.chain_arrays = export_chain(self._chain)  # what the native loop evaluates
        root = self._chain.get_frame_names(exclude_fixed=False)[0]
        self._root_body = arm.resolve_id(self.model, mujoco.mjtObj.mjOBJ_BODY, root, "chain root body")
        self._q_torch = torch.from_numpy(self._qpos)  # shares memory with mjData's qpos: [n]
        self._T_wb = np.eye(4)  # the chain's root in the world, set by reset() (the native loop reads it)
        # the TCP pose comes from the chain: the law and tcp_pose() read these instead of mjData's site
        self._xpos, self._xmat = np.zeros(3), np.zeros(9)

    def _jacobian_mujoco(self):
        mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.site_id)
        if not self._J_is_full:
            self._J[:] = self._Jfull[:, self._dslice]

    def _jacobian_pk(self):
        """Pose and Jacobian from pytorch-kinematics' chain, moved from its root frame to the world."""
        with torch.no_grad():
            Jb, tf = self._chain.jacobian(self._q_torch[None], ret_eef_pose=True)  # [1, 6, n], [1, 4, 4]
        Jb, tf = Jb.numpy()[0], tf.numpy()[0]
        R_wb, p_wb = self._T_wb[:3, :3], self._T_wb[:3, 3]
        np.dot(R_wb, Jb[:3], out=self._J[:3])
        np.dot(R_wb, Jb[3:], out=self._J[3:])
        self._xpos[:] = R_wb @ tf[:3, 3] + p_wb
        self._xmat[:] = (R_wb @ tf[:3, :3]).reshape(9)

    def jacobian(self) -> np.ndarray:
        """The TCP's world-frame geometric Jacobian ``[6, n]`` from the selected backend (a copy)."""
        self._jacobian()
        return self._J.copy()

    # ---------------------------------------------------------------- set-points
    def tcp_pose(self) -> np.ndarray:
        """Current TCP pose in the world ``[7]`` (the backend's: MuJoCo's site or the chain's end)."""
        if self._chain is not None:
            self._jacobian_pk()
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, self._xmat)
        return np.concatenate([self._xpos, quat])

    def reset(self, q_nullspace: Sequence[float] | None = None, pose_world: Sequence[float] | None = None):
        """Start an episode.

        Set-point, filter state and target go to ``pose_world`` (default: the current TCP pose), the
        null-space posture to ``q_nullspace`` (default: the current joints), and the torque-rate limiter to
        the law's output for the current state. Kinematics in ``data`` must be current (``mj_forward``).
        """
        if self._chain is not None:  # the chain's root (the robot base body) in the world
            self._T_wb[:3, :3] = self.data.xmat[self._root_body].reshape(3, 3)
            self._T_wb[:3, 3] = self.data.xpos[self._root_body]
        if q_nullspace is None:
            self._q_ns[:] = self._qpos
        else:
            q_ns = np.asarray(q_nullspace, dtype=np.float64)
            if q_ns.shape != (self.n,) or not np.all(np.isfinite(q_ns)):
                raise ValueError(f"q_nullspace: expected {self.n} finite joint angles, got {q_ns.tolist()}")
            self._q_ns[:] = q_ns
        pose = self.tcp_pose() if pose_world is None else check_pose(pose_world, "pose_world")
        self._p_des[:], self._q_des[:] = pose[:3], pose[3:]
        self._p_tgt[:], self._q_tgt[:] = pose[:3], pose[3:]
        np.multiply(self._p_tgt, self._alpha, out=self._a_p_tgt)
        self._law(rate_limit=False)  # tau_prev <- the law's output at the start, clipped to the limits

    def set_target(self, pose_world: Sequence[float]):
        """The 10 Hz set-point ``x_des [7]`` in the world; the 1 kHz filter moves towards it."""
        pose = check_pose(pose_world, "pose_world")
        if pose[3:] @ self._q_des < 0:
            pose[3:] *= -1.0
        self._p_tgt[:], self._q_tgt[:] = pose[:3], pose[3:]
        np.multiply(self._p_tgt, self._alpha, out=self._a_p_tgt)

    @property
    def target(self) -> np.ndarray:
        """The last 10 Hz target ``[7]`` (world)."""
        return np.concatenate([self._p_tgt, self._q_tgt])

    @property
    def setpoint(self) -> np.ndarray:
        """The filtered set-point ``[7]`` the law tracks now (world)."""
        return np.concatenate([self._p_des, self._q_des])

    @property
    def q_nullspace(self) -> np.ndarray:
        return self._q_ns.copy()

    # ---------------------------------------------------------------- the 1 kHz law
    def compute(self, write_ctrl: bool = False) -> np.ndarray:
        """One tick: filter step of the set-point, then the law. Returns ``tau [n]`` (a copy); with
        ``write_ctrl`` also writes it to the actuators' ``ctrl``."""
        # franka_ros filter: p_d <- a p_t + (1 - a) p_d; q_d <- slerp(q_d, q_t, a)
        #                                                    = q_d exp(a log(q_d^-1 q_t)).
        np.multiply(self._p_des, 1.0 - self._alpha, out=self._p_des)
        np.add(self._p_des, self._a_p_tgt, out=self._p_des)
        mujoco.mju_subQuat(self._rloc, self._q_tgt, self._q_des)
        mujoco.mju_quatIntegrate(self._q_des, self._rloc, self._alpha)
        tau = self._law(rate_limit=True)  # the buffer self._tau_prev
        if write_ctrl:
            if self._ctrl is not None:
                self._ctrl[:] = tau
            else:
                self.data.ctrl[self.actuator_ids] = tau
        return tau.copy()

    def run(self, n_ticks: int, zero_ctrl: bool = False) -> tuple[int, bool, int]:
        """``n_ticks`` control ticks, each :meth:`compute` with ``ctrl`` written, then a physics step in
        dm_control's legacy order (``mj_step2`` + ``mj_step1``; ``mj_step`` + ``mj_step1`` for RK4), in one
        native call with ``loop == "native"``.

        From the first non-finite torque on (or from the start with ``zero_ctrl``) the motors get zero and
        the law is no longer evaluated. The loop stops after the first tick that raises a new MuJoCo warning
        (what dm_control reports as a ``PhysicsError``).

        Returns:
            ``(ticks done, torques zeroed, bitmask of the newly raised mjtWarning)``.
        """
        if isinstance(n_ticks, bool) or not isinstance(n_ticks, (int, np.integer)) or n_ticks < 0:
            raise ValueError(f"n_ticks: expected a non-negative integer, got {n_ticks!r}")
        if self._native is not None:
            return self._native.run(int(n_ticks), bool(zero_ctrl))
        m, d, warn = self.model, self.data, self._warnings
        before = warn.copy()
        zeroed = bool(zero_ctrl)
        for k in range(int(n_ticks)):
            if not zeroed:
                tau = self.compute(write_ctrl=True)
                zeroed = not np.isfinite(tau).all()
            if zeroed:
                d.ctrl[self.actuator_ids] = 0.0
            before[:] = warn
            if self._rk4:
                mujoco.mj_step(m, d)
            else:
                mujoco.mj_step2(m, d)
            mujoco.mj_step1(m, d)
            new = np.flatnonzero(warn > before)
            if new.size:
                return k + 1, zeroed, int(sum(1 << int(i) for i in new))
        return int(n_ticks), zeroed, 0

    def _law(self, rate_limit: bool) -> np.ndarray:
        """The law on the current state and filtered set-point, into ``self._tau_prev`` (the same maths as
        :func:`impedance_torque`, on preallocated buffers: about 30 NumPy/MuJoCo calls per tick)."""
        J, A, u, v, ft, F, t, tau = self._J, self._A, self._u, self._v, self._ft, self._F, self._t, self._tau
        self._jacobian()
        self._errors()  # u[:6] = [p_des - p; q_des ⊖ q]
        np.subtract(self._q_ns, self._qpos, out=self._ens)  # u[6:] = q_ns - q
        # [F; t] = [K; k_ns] u - [D; d_ns] [J dq; dq]: the wrench F = K e - D J dq and the posture torque t
        np.dot(A, self._qvel, out=v)
        np.multiply(self._G1, u, out=ft)
        np.multiply(self._G2, v, out=v)
        np.subtract(ft, v, out=ft)
        # Null space: N t = t - J^T x, x = (J J^T + λI)^{-1} J t, folded into F: J^T (F - x) + t
        np.dot(J, self._JT, out=self._JJt)
        self._JJt_diag += self._reg
        mujoco.mju_cholFactor(self._JJt, 0.0)
        np.dot(J, t, out=self._v6)
        mujoco.mju_cholSolve(self._x6, self._JJt, self._v6)
        np.subtract(F, self._x6, out=F)
        if self.block_ids:  # the controller's model does not know the block: F - w_b (see __init__)
            np.dot(self._block_B, self._xmat, out=self._wb)
            np.subtract(F, self._wb, out=F)
            np.subtract(F, self._block_c, out=F)
        # tau = J^T (F - x - w_b) + t + qfrc_bias
        np.dot(self._AT, ft, out=tau)
        np.add(tau, self._bias_full, out=tau)
        out = self._tau_prev
        if rate_limit:  # |tau - tau_prev| <= rate dt, then |tau| <= limit, into tau_prev
            np.subtract(tau, out, out=tau)
            np.clip(tau, self._neg_rate_step, self._rate_step, out=tau)
            np.add(tau, out, out=tau)
        np.clip(tau, self._neg_limits, self.torque_limits, out=out)
        return out

    def _errors(self):
        """``p_des - p`` and ``q_des ⊖ q`` in the world frame (mju_subQuat gives it in the TCP frame)."""
        np.subtract(self._p_des, self._xpos, out=self._perr)
        mujoco.mju_mat2Quat(self._qcur, self._xmat)
        mujoco.mju_subQuat(self._rloc, self._q_des, self._qcur)
        mujoco.mju_mulMatVec3(self._rerr, self._xmat, self._rloc)

    def bias_model(self) -> np.ndarray:
        """The controller's ``C(q, dq) dq + g(q)`` ``[n]``: MuJoCo's ``qfrc_bias`` less the red shape's
        gravity torque ``J_com^T (-m g)`` when its mass is unknown (a copy, for inspection and tests)."""
        self._jacobian()
        np.dot(self._block_B, self._xmat, out=self._wb)
        np.add(self._wb, self._block_c, out=self._wb)
        if not self.block_ids:
            self._wb[:] = 0.0
        return self._bias_full - self._J.T @ self._wb

    def state_errors(self) -> tuple[np.ndarray, np.ndarray]:
        """``(p_des - p [3], q_des ⊖ q [3])`` against the filtered set-point, world frame (copies)."""
        if self._chain is not None:  # the chain backend's pose
            self._jacobian_pk()
        self._errors()
        return self._perr.copy(), self._rerr.copy()
