"""The Ubongo insertion task as a dm_control composer task (paper Sec. IV-A).

One episode: the Panda holds the red shape (the interest object I) somewhere in the start region about 15 cm
above its inserted pose in the pocket formed by the blue (target, frame T) and green shapes. Every policy step
(10 Hz) the action, the desired end-effector (TCP) pose in T, becomes the set-point of the Cartesian impedance
controller (Sec. III-A), which runs at 1 kHz: in :meth:`UbongoInsertion.before_substep` under a plain
``composer.Environment`` (the Python loop, one hook call per tick), or in one native call per policy step
(:meth:`UbongoInsertion.control_step`) under :class:`UbongoEnvironment`, which the TorchRL env uses. After
``max_steps`` policy steps (100) the episode is truncated; it terminates with success when the red shape is
within 5 mm and 5 degrees of its inserted pose.

Frames: the controller works in MuJoCo's world frame W; actions and observations are in T, fixed in the world
(``X_WT`` from the board's ``target_site``). The grasp ``X_IE`` the model holds is the *true* one; the nominal
and the ``interest_pose`` observation use the *assumed* one, off by the configured grasp error
(:class:`~torchrl_residual.envs.controller.UnmodelledEffects`); reward and success use the true red shape
pose.

Time is counted in policy steps (an integer counter), never in accumulated float seconds.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch
from absl import logging
from dm_control import composer
from dm_control.composer.observation import observable
from dm_control.rl import control

from torchrl_residual import geometry as geo
from torchrl_residual.demos import GOAL_POSE
from torchrl_residual.envs.config import UbongoEnvConfig
from torchrl_residual.envs.controller import CartesianImpedanceController
from torchrl_residual.envs.kinematics import IKConvergenceError, solve_ik
from torchrl_residual.envs.panda import HOME_QPOS
from torchrl_residual.envs.scene import build_arena

__all__ = ["UbongoInsertion", "UbongoEnvironment", "pose_reward"]

_POSE_DIM = 7
_IDENTITY_POSE = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])


def _pose_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``X_a X_b`` of two ``[7]`` poses with MuJoCo's C helpers (the per-step path: torch costs ~100x more at
    batch 1); same convention as :func:`torchrl_residual.geometry.pose_compose`."""
    out = np.empty(7)
    mujoco.mju_rotVecQuat(out[:3], b[:3], a[3:])
    out[:3] += a[:3]
    mujoco.mju_mulQuat(out[3:], a[3:], b[3:])
    return out


def _pose_inv(a: np.ndarray) -> np.ndarray:
    """``X_a^{-1}`` of a ``[7]`` pose."""
    out = np.empty(7)
    mujoco.mju_negQuat(out[3:], a[3:])
    mujoco.mju_rotVecQuat(out[:3], -a[:3], out[3:])
    return out


def _angle(q1: np.ndarray, q2: np.ndarray) -> float:
    """Shortest-path angle between two unit quaternions, ``|q1 ⊖ q2|`` in radians."""
    v = np.empty(3)
    mujoco.mju_subQuat(v, q1, q2)
    return float(np.linalg.norm(v))


def pose_reward(
    interest_pose_t: torch.Tensor, goal_pose: torch.Tensor, w_p: float, w_q: float
) -> torch.Tensor:
    """The paper's dense reward (Sec. IV-A) on the interest object's pose in T, batched ``[*B, 7] -> [*B]``.

    ``r = -w_p sum_i |p_goal,i - p_i| - w_q ||q_goal ⊖ q||`` (positions in metres, the orientation error as a
    shortest-path axis-angle in radians).
    """
    pos_err = (goal_pose[..., :3] - interest_pose_t[..., :3]).abs().sum(-1)  # [*B]
    rot_err = geo.quat_angle(goal_pose[..., 3:], interest_pose_t[..., 3:])  # [*B]
    return -w_p * pos_err - w_q * rot_err


class UbongoInsertion(composer.Task):
    """Insert the red shape into the Ubongo board with a low-gain Cartesian impedance controller.

    Args:
        config: the validated :class:`UbongoEnvConfig` (default: the paper's set-up).

    The action (``[x, y, z, qw, qx, qy, qz]``, desired TCP pose in T) is clipped to ``config.workspace`` and
    its quaternion normalised; a non-finite action raises ``ValueError`` naming ``action``. Observables:
    ``ee_pose`` (TCP in T, the paper's state), ``interest_pose`` (I in T through the assumed grasp),
    ``step_count``, ``success``, ``unstable``.
    """

    def __init__(self, config: UbongoEnvConfig | None = None):
        self._config = config = config if config is not None else UbongoEnvConfig()
        self._arena, self._panda, self._board = build_arena(config.scene)
        physics_timestep = float(self._arena.mjcf_model.option.timestep or 0.002)
        self.set_timesteps(
            control_timestep=config.physics_steps_per_action * physics_timestep,
            physics_timestep=physics_timestep,
        )
        self._low = np.array([*config.workspace.low, -1.0, -1.0, -1.0, -1.0])
        self._high = np.array([*config.workspace.high, 1.0, 1.0, 1.0, 1.0])
        self._goal = GOAL_POSE.to(torch.float64).numpy().copy()
        self._controller: CartesianImpedanceController | None = None
        self._x_wt = _IDENTITY_POSE.copy()  # world pose of the target frame, set after compile
        self._x_tw = _IDENTITY_POSE.copy()
        self._true_grasp = _IDENTITY_POSE.copy()
        self._assumed_grasp = _IDENTITY_POSE.copy()
        self._inv_assumed_grasp = _IDENTITY_POSE.copy()
        self._step_count = 0
        self._success = False
        self._unstable = False
        self._reward = 0.0
        self._true_interest = _IDENTITY_POSE.copy()
        self._observables = {
            "ee_pose": observable.Generic(self._observe_ee_pose),
            "interest_pose": observable.Generic(self._observe_interest_pose),
            "step_count": observable.Generic(lambda physics: np.array([self._step_count], dtype=np.int64)),
            "success": observable.Generic(lambda physics: np.array([self._success])),
            "unstable": observable.Generic(lambda physics: np.array([self._unstable])),
        }
        for obs in self._observables.values():
            obs.enabled = True

    # ------------------------------------------------------------------ structure
    @property
    def root_entity(self):
        return self._arena

    @property
    def config(self) -> UbongoEnvConfig:
        return self._config

    @property
    def panda(self):
        return self._panda

    @property
    def board(self):
        return self._board

    @property
    def task_observables(self):
        return self._observables

    @property
    def controller(self) -> CartesianImpedanceController | None:
        return self._controller

    @property
    def step_count(self) -> int:
        return self._step_count

    @property
    def success(self) -> bool:
        return self._success

    @property
    def unstable(self) -> bool:
        return self._unstable

    @property
    def target_frame(self) -> np.ndarray:
        """``X_WT``, the target frame T in the world, ``[7]``."""
        return self._x_wt.copy()

    @property
    def true_grasp(self) -> np.ndarray:
        """``X_IE`` of the model (what the physics holds), ``[7]``."""
        return self._true_grasp.copy()

    @property
    def grasp_pose(self) -> np.ndarray:
        """The assumed ``X_IE`` (with the grasp error) the nominal and observations use, ``[7]``."""
        return self._assumed_grasp.copy()

    def action_spec(self, physics):
        from dm_env import specs

        return specs.BoundedArray(
            shape=(_POSE_DIM,),
            dtype=np.float64,
            minimum=self._low,
            maximum=self._high,
            name="\t".join(["x", "y", "z", "qw", "qx", "qy", "qz"]),
        )

    # ------------------------------------------------------------------ poses
    def _site_pose_world(self, physics, site) -> np.ndarray:
        bound = physics.bind(site)
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, np.asarray(bound.xmat, dtype=np.float64))
        return np.concatenate([np.asarray(bound.xpos, dtype=np.float64), quat])

    def _in_target(self, pose_world: np.ndarray) -> torch.Tensor:
        return _pose_mul(self._x_tw, pose_world)

    def _observe_ee_pose(self, physics) -> np.ndarray:
        return self._in_target(self._site_pose_world(physics, self._panda.tcp_site))

    def _observe_interest_pose(self, physics) -> np.ndarray:
        x_te = self._in_target(self._site_pose_world(physics, self._panda.tcp_site))
        return _pose_mul(x_te, self._inv_assumed_grasp)

    # ------------------------------------------------------------------ episode
    def after_compile(self, physics, random_state):
        cfg = self._config
        physics.forward()
        self._x_wt = self._site_pose_world(physics, self._board.target_site)
        self._x_tw = _pose_inv(self._x_wt)
        self._hand_force_world = np.empty(3)  # [3], the pull in W (N)
        mujoco.mju_rotVecQuat(self._hand_force_world, np.asarray(cfg.effects.hand_force), self._x_wt[3:])
        self._hand_body = physics.bind(self._panda.mjcf_model.find("body", "hand"))
        self._true_grasp = np.asarray(self._panda.grasp_pose(physics), dtype=np.float64)
        self._assumed_grasp = np.asarray(cfg.effects.assumed_grasp(self._true_grasp), dtype=np.float64)
        self._inv_assumed_grasp = _pose_inv(self._assumed_grasp)
        self._arm_qpos = physics.bind(self._panda.joints).qpos  # view into data.qpos
        self._arm_qvel = physics.bind(self._panda.joints).qvel  # for writing only: reads are not refreshed
        self._arm_dofs = np.asarray(physics.bind(self._panda.joints).dofadr)  # read data.qvel[...] instead
        self._ctrl_ids = np.asarray(physics.bind(self._panda.actuators).element_id)
        self._controller = CartesianImpedanceController.from_physics(
            physics,
            cfg.gains,
            cfg.effects,
            backend=cfg.jacobian_backend,
            site=int(physics.bind(self._panda.tcp_site).element_id),
            joints=[int(i) for i in physics.bind(self._panda.joints).element_id],
            actuators=[int(i) for i in self._ctrl_ids],
            loop=cfg.control_loop,
        )

    def initialize_episode(self, physics, random_state):
        """Sample the red shape's start in the start region, place the arm there by IK, reset the control."""
        cfg = self._config
        generator = torch.Generator().manual_seed(int(random_state.randint(0, 2**31 - 1)))
        home = np.asarray(HOME_QPOS, dtype=np.float64)
        q = None
        for _ in range(cfg.ik_attempts):
            start = cfg.start_region.sample(1, generator)[0].to(torch.float64).numpy()  # [7] X_TI
            target = _pose_mul(_pose_mul(self._x_wt, start), self._true_grasp)  # [7] X_WE
            try:
                q = solve_ik(physics, target, home)
                break
            except IKConvergenceError:
                q = None
        if q is None:
            raise composer.EpisodeInitializationError(
                f"inverse kinematics did not converge for {cfg.ik_attempts} start poses from the start region"
            )
        self._arm_qpos[:] = q
        self._arm_qvel[:] = 0.0
        self._hand_body.xfrc_applied[:3] = self._hand_force_world  # the unmodelled pull (reset zeroes it)
        physics.forward()
        self._controller.reset(q, self._site_pose_world(physics, self._panda.tcp_site))
        self._step_count = 0
        self._unstable = False
        self._update_outcome(physics)

    def before_step(self, physics, action, random_state):
        """The policy's set-point: desired TCP pose in T, clipped and normalised, to the controller in W."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (_POSE_DIM,):
            raise ValueError(f"action: expected shape (7,) [x, y, z, qw, qx, qy, qz], got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action: contains NaN or Inf: {a}")
        norm = np.linalg.norm(a[3:])
        if norm < 1e-9:
            raise ValueError("action: the quaternion part has zero norm")
        pose_t = np.concatenate([np.clip(a[:3], self._low[:3], self._high[:3]), a[3:] / norm])
        self._controller.set_target(_pose_mul(self._x_wt, pose_t))

    def before_substep(self, physics, action, random_state):
        """The 1 kHz impedance law: torques to the motors (zero once a blow-up was detected)."""
        if self._unstable:
            physics.data.ctrl[self._ctrl_ids] = 0.0
            return
        tau = self._controller.compute(write_ctrl=True)
        if not np.isfinite(tau).all():
            self._unstable = True
            physics.data.ctrl[self._ctrl_ids] = 0.0

    def control_step(self, physics, n_ticks: int) -> tuple[int, int]:
        """``n_ticks`` of :meth:`before_substep` + physics step in one call of the controller's ``run`` (the
        native loop): same torques, same blow-up handling.

        Returns:
            ``(ticks done, bitmask of newly raised mjtWarning)``; the ticks stop at the first new warning.
        """
        ticks, zeroed, mask = self._controller.run(n_ticks, zero_ctrl=self._unstable)
        self._unstable = self._unstable or zeroed
        return ticks, mask

    def after_step(self, physics, random_state):
        self._step_count += 1
        data = physics.data
        if not self._unstable:
            warnings = sum(int(data.warning[i].number) for i in range(int(mujoco.mjtWarning.mjNWARNING)))
            self._unstable = bool(
                warnings > 0
                or not np.isfinite(data.qpos).all()
                or not np.isfinite(data.qvel).all()
                or np.abs(data.qvel[self._arm_dofs]).max() > self._config.unstable_qvel
            )
        if not self._unstable:
            self._update_outcome(physics)
        else:  # the state is meaningless: keep the last stable reward, no success
            self._success = False

    def _update_outcome(self, physics):
        cfg = self._config
        interest = self._in_target(self._site_pose_world(physics, self._panda.interest_site))  # [7] true X_TI
        self._true_interest = interest
        ang_err = _angle(self._goal[3:], interest[3:])
        # the paper's reward, as pose_reward (which the tests check this against)
        self._reward = float(
            -cfg.reward.w_p * np.abs(self._goal[:3] - interest[:3]).sum() - cfg.reward.w_q * ang_err
        )
        pos_err = float(np.linalg.norm(interest[:3] - self._goal[:3]))
        self._success = pos_err < cfg.success_position_tol and ang_err < cfg.success_angle_tol

    def privileged_state(self, physics) -> np.ndarray:
        """``[21]``: arm joint velocities (7), the controller's filtered set-point in T (7), the true interest
        pose in T (7): the state the paper's 7-D observation does not show (an asymmetric critic's input)."""
        setpoint = self._controller.setpoint if self._controller is not None else self._x_wt
        return np.concatenate(
            [
                np.array(physics.data.qvel[self._arm_dofs], dtype=np.float64),
                self._in_target(setpoint),
                self._true_interest,
            ]
        )

    @property
    def true_interest_pose(self) -> np.ndarray:
        """The red shape's true pose in T after the last step, ``[7]`` (what reward and success use)."""
        return self._true_interest.copy()

    def get_reward(self, physics) -> float:
        return self._reward

    def get_discount(self, physics) -> float:
        return 0.0 if self._success else 1.0

    def should_terminate_episode(self, physics) -> bool:
        return self._success or self._unstable or self._step_count >= self._config.max_steps


class UbongoEnvironment(composer.Environment):
    """``composer.Environment`` whose control step runs the controller's loop in one call.

    With the task's controller on the native loop (``controller.loop == "native"``), :meth:`step` does what
    ``composer.Environment.step`` does (``before_step``, the observation schedule, ``after_step``, reward,
    discount, termination, a ``PhysicsError`` on a new MuJoCo warning) but replaces the ``n`` Python
    ``before_substep`` + ``physics.step()`` calls by :meth:`UbongoInsertion.control_step`. It falls back to
    composer's own step when that would change the semantics: the Python loop, ``legacy_step=False``, any
    ``before_substep``/``after_substep`` hook of an entity or an extra hook, or an observable sampled inside
    the control step (only the default schedule, one sample at the end, can skip the intermediate updates).
    """

    def _native_step_ok(self) -> bool:
        task = self._task
        hooks = self._hooks
        return (
            isinstance(task, UbongoInsertion)
            and task.controller is not None
            and task.controller.loop == "native"
            and self._legacy_step
            and not hooks._before_substep.entity_hooks
            and not hooks._before_substep.extra_hooks
            and not hooks._after_substep.entity_hooks
            and not hooks._after_substep.extra_hooks
        )

    def _intermediate_samples(self, n: int) -> bool:
        """Whether an enabled observable is scheduled before the last substep of this control step."""
        updater = self._observation_updater
        last = updater._step_counter + n - 1
        return any(e.update_schedule and e.update_schedule[0][0] <= last for e in updater._enabled_list)

    def step(self, action):
        if self._reset_next_step or not self._native_step_ok():
            return super().step(action)
        import dm_env

        physics, proxy = self._physics, self._physics_proxy
        self._hooks.before_step(proxy, action, self._random_state)
        updater = self._observation_updater
        updater.prepare_for_next_control_step()
        n = self._n_sub_steps
        physics_is_divergent = False
        if self._intermediate_samples(n):
            try:
                for i in range(n):
                    self._substep(action)
                    if i < n - 1:
                        updater.update()
            except control.PhysicsError as err:
                if self._raise_exception_on_physics_error:
                    raise
                logging.warning(err)
                physics_is_divergent = True
        else:
            done = 0
            while done < n:
                ticks, mask = self._task.control_step(proxy, n - done)
                done += ticks
                if mask:
                    names = [w for i, w in enumerate(mujoco.mjtWarning.__members__) if mask >> i & 1]
                    message = f"Physics state is invalid. Warning(s) raised: {', '.join(names)}"
                    if not physics._warnings_cause_exception:  # inside suppress_physics_errors: go on
                        logging.warning(message)
                        continue
                    if self._raise_exception_on_physics_error:
                        updater._step_counter += done - 1
                        raise control.PhysicsError(message)
                    logging.warning(message)
                    physics_is_divergent = True
                    break
            updater._step_counter += done - 1  # the n - 1 updates composer makes between substeps
        self._hooks.after_step(proxy, self._random_state)
        updater.update()
        if not physics_is_divergent:
            reward = self._task.get_reward(proxy)
            discount = self._task.get_discount(proxy)
            terminating = self._task.should_terminate_episode(proxy) or physics.time() >= self._time_limit
        else:
            reward, discount, terminating = 0.0, 0.0, True
        obs = updater.get_observation()
        if not terminating:
            return dm_env.TimeStep(dm_env.StepType.MID, reward, discount, obs)
        self._reset_next_step = True
        return dm_env.TimeStep(dm_env.StepType.LAST, reward, discount, obs)
