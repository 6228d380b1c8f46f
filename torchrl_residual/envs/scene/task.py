"""The Ubongo insertion task as a dm_control composer task (paper Sec. IV-A).

One episode: the Panda holds the red shape (the interest object I) somewhere in the start region about 15 cm
above its inserted pose in the pocket formed by the blue (target, frame T) and green shapes. Every policy step
(10 Hz) the action, the desired end-effector (TCP) pose in T, becomes the set-point of the Cartesian impedance
controller (Sec. III-A), which runs at 1 kHz: in :meth:`UbongoInsertion.before_substep` under a plain
``composer.Environment`` (the Python loop, one hook call per tick), or in one native call per policy step
(:meth:`UbongoInsertion.control_step`) under :class:`~torchrl_residual.envs.environment.UbongoEnvironment`,
which the TorchRL env uses. After ``max_steps`` policy steps (100) the episode is truncated; it terminates
with success when the red shape is within 5 mm and 5 degrees of its inserted pose.

Frames: the controller works in MuJoCo's world frame W; actions and observations are in T, fixed in the world
(``X_WT`` from the board's ``target_site``). The grasp ``X_IE`` the model holds is the *true* one; the nominal
and the ``interest_pose`` observation use the *assumed* one, off by the configured grasp error
(:class:`~torchrl_residual.envs.robot.gains.UnmodelledEffects`); reward and success use the true red shape
pose.

Time is counted in policy steps (an integer counter), never in accumulated float seconds.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch
from dm_control import composer
from dm_control.composer.observation import observable

from torchrl_residual import geometry as geo
from torchrl_residual.demos import GOAL_POSE
from torchrl_residual.envs import poses
from torchrl_residual.envs.config import UbongoEnvConfig
from torchrl_residual.envs.poses import IDENTITY_POSE, pose_inv, pose_mul, site_pose
from torchrl_residual.envs.robot.controller import CartesianImpedanceController
from torchrl_residual.envs.robot.kinematics import IKConvergenceError, solve_ik
from torchrl_residual.envs.robot.panda import HOME_QPOS
from torchrl_residual.envs.scene.board import build_arena

__all__ = ["UbongoInsertion", "pose_reward", "episode_seed"]


def episode_seed(random_state: np.random.RandomState) -> int:
    """The seed of one episode's start, drawn from composer's random state: one draw per reset (a reset that
    composer retries after a failed initialisation draws again)."""
    return int(random_state.randint(0, 2**31 - 1))


_POSE_DIM = 7


def pose_reward(
    interest_pose_t: torch.Tensor | np.ndarray, goal_pose: torch.Tensor | np.ndarray, w_p: float, w_q: float
) -> torch.Tensor | np.ndarray:
    """The paper's dense reward (Sec. IV-A) on the interest object's pose in T, batched ``[*B, 7] -> [*B]``.

    .. math::

        r = -w_p \\sum_i |p_{goal,i} - p_i| - w_q \\lVert q_{goal} \\ominus q \\rVert

    with positions in metres and the orientation error a shortest-path axis-angle in radians. The task
    rewards every step with it, on the red shape's true pose. Torch tensors give a tensor
    (:func:`torchrl_residual.geometry.quat_angle`), NumPy arrays an array
    (:func:`torchrl_residual.envs.poses.quat_angle`, one MuJoCo call: the task's per-step path, where torch's
    overhead at batch 1 would cost about as much as the physics; ``benchmarks/env_step.py`` times both).

    Examples:
        >>> import torch
        >>> from torchrl_residual.envs import pose_reward
        >>> goal = torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
        >>> pose = torch.tensor([0.01, -0.02, 0.0, 1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
        >>> round(float(pose_reward(pose, goal, w_p=100.0, w_q=50.0)), 9)
        -3.0
    """
    quat_angle = poses.quat_angle
    if isinstance(interest_pose_t, torch.Tensor) or isinstance(goal_pose, torch.Tensor):
        interest_pose_t, goal_pose = torch.as_tensor(interest_pose_t), torch.as_tensor(goal_pose)
        quat_angle = geo.quat_angle
    pos_err = abs(goal_pose[..., :3] - interest_pose_t[..., :3]).sum(-1)  # [*B]
    rot_err = quat_angle(goal_pose[..., 3:], interest_pose_t[..., 3:])  # [*B]
    return -w_p * pos_err - w_q * rot_err


class UbongoInsertion(composer.Task):
    """Insert the red shape into the Ubongo board with a low-gain Cartesian impedance controller.

    Args:
        config: the validated :class:`UbongoEnvConfig` (default: the paper's set-up).

    The action (``[x, y, z, qw, qx, qy, qz]``, desired TCP pose in T) is clipped to ``config.workspace`` and
    its quaternion normalised; a non-finite action raises ``ValueError`` naming ``action``. Observables:
    ``ee_pose`` (TCP in T, the paper's state), ``interest_pose`` (I in T through the assumed grasp),
    ``step_count``, ``success``, ``unstable``.

    Examples:
        >>> from dm_control import composer
        >>> from torchrl_residual.envs import UbongoEnvConfig, UbongoInsertion
        >>> task = UbongoInsertion(UbongoEnvConfig(max_steps=3, control_loop="python"))
        >>> env = composer.Environment(task, strip_singleton_obs_buffer_dim=True)
        >>> timestep = env.reset()
        >>> timestep = env.step(timestep.observation["ee_pose"])  # 100 ticks of before_substep
        >>> task.step_count, task.success, timestep.reward < 0
        (1, False, True)
    """

    def __init__(self, config: UbongoEnvConfig | None = None):
        self.config = config = config if config is not None else UbongoEnvConfig()
        self._arena, self.panda, self.board = build_arena(config.scene, config.effects)
        physics_timestep = float(self._arena.mjcf_model.option.timestep or 0.002)
        self.set_timesteps(
            control_timestep=config.physics_steps_per_action * physics_timestep,
            physics_timestep=physics_timestep,
        )
        self._low = np.array([*config.workspace.low, -1.0, -1.0, -1.0, -1.0])
        self._high = np.array([*config.workspace.high, 1.0, 1.0, 1.0, 1.0])
        self._goal = GOAL_POSE.numpy().copy()  # [7] float64, the inserted pose of I in T
        self.controller: CartesianImpedanceController | None = None
        self.start_draws = 0  # episode seeds drawn since UbongoEnv._reset zeroed it (its reset_draws)
        self._x_wt = IDENTITY_POSE.copy()  # world pose of the target frame, set after compile
        self._x_tw = IDENTITY_POSE.copy()
        self._true_grasp = IDENTITY_POSE.copy()
        self._assumed_grasp = IDENTITY_POSE.copy()
        self._inv_assumed_grasp = IDENTITY_POSE.copy()
        self.step_count = 0
        self.success = False
        self.unstable = False
        self._reward = 0.0
        self._true_interest = IDENTITY_POSE.copy()
        self._observables = {
            "ee_pose": observable.Generic(self._observe_ee_pose),
            "interest_pose": observable.Generic(self._observe_interest_pose),
            "step_count": observable.Generic(lambda physics: np.array([self.step_count], dtype=np.int64)),
            "success": observable.Generic(lambda physics: np.array([self.success])),
            "unstable": observable.Generic(lambda physics: np.array([self.unstable])),
        }
        for obs in self._observables.values():
            obs.enabled = True

    # ------------------------------------------------------------------ structure
    @property
    def root_entity(self):
        return self._arena

    @property
    def task_observables(self):
        return self._observables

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
    def _in_target(self, pose_world: np.ndarray) -> np.ndarray:
        return pose_mul(self._x_tw, pose_world)

    def _observe_ee_pose(self, physics) -> np.ndarray:
        return self._in_target(site_pose(physics, self.panda.tcp_site))

    def _observe_interest_pose(self, physics) -> np.ndarray:
        x_te = self._in_target(site_pose(physics, self.panda.tcp_site))
        return pose_mul(x_te, self._inv_assumed_grasp)

    # ------------------------------------------------------------------ episode
    def after_compile(self, physics, random_state):
        cfg = self.config
        physics.forward()
        self._x_wt = site_pose(physics, self.board.target_site)
        self._x_tw = pose_inv(self._x_wt)
        self._hand_force_world = np.empty(3)  # [3], the pull in W (N)
        mujoco.mju_rotVecQuat(self._hand_force_world, np.asarray(cfg.effects.hand_force), self._x_wt[3:])
        self._hand_body = physics.bind(self.panda.mjcf_model.find("body", "hand"))
        self._true_grasp = np.asarray(self.panda.grasp_pose(physics), dtype=np.float64)
        self._assumed_grasp = np.asarray(cfg.effects.assumed_grasp(self._true_grasp), dtype=np.float64)
        self._inv_assumed_grasp = pose_inv(self._assumed_grasp)
        self._arm_qpos = physics.bind(self.panda.joints).qpos  # view into data.qpos
        self._arm_qvel = physics.bind(self.panda.joints).qvel  # for writing only: reads are not refreshed
        self._arm_dofs = np.asarray(physics.bind(self.panda.joints).dofadr)  # read data.qvel[...] instead
        self._ctrl_ids = np.asarray(physics.bind(self.panda.actuators).element_id)
        self.controller = CartesianImpedanceController.from_physics(
            physics,
            cfg.gains,
            cfg.effects,
            backend=cfg.jacobian_backend,
            site=int(physics.bind(self.panda.tcp_site).element_id),
            joints=[int(i) for i in physics.bind(self.panda.joints).element_id],
            actuators=[int(i) for i in self._ctrl_ids],
            loop=cfg.control_loop,
        )

    def initialize_episode(self, physics, random_state):
        """Sample the red shape's start in the start region, place the arm there by IK, reset the control."""
        cfg = self.config
        generator = torch.Generator().manual_seed(episode_seed(random_state))
        self.start_draws += 1
        home = np.asarray(HOME_QPOS, dtype=np.float64)
        q = None
        for _ in range(cfg.ik_attempts):
            start = cfg.start_region.sample(1, generator)[0].to(torch.float64).numpy()  # [7] X_TI
            target = pose_mul(pose_mul(self._x_wt, start), self._true_grasp)  # [7] X_WE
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
        self.controller.reset(q, site_pose(physics, self.panda.tcp_site))
        self.step_count = 0
        self.unstable = False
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
        self.controller.set_target(pose_mul(self._x_wt, pose_t))

    def before_substep(self, physics, action, random_state):
        """The 1 kHz impedance law: torques to the motors (zero once a blow-up was detected)."""
        if self.unstable:
            physics.data.ctrl[self._ctrl_ids] = 0.0
            return
        tau = self.controller.compute(write_ctrl=True)
        if not np.isfinite(tau).all():
            self.unstable = True
            physics.data.ctrl[self._ctrl_ids] = 0.0

    def control_step(self, physics, n_ticks: int) -> tuple[int, int]:
        """``n_ticks`` of :meth:`before_substep` + physics step in one call of the controller's ``run`` (the
        native loop): same torques, same blow-up handling.

        Returns:
            ``(ticks done, bitmask of newly raised mjtWarning)``; the ticks stop at the first new warning.
        """
        ticks, zeroed, mask = self.controller.run(n_ticks, zero_ctrl=self.unstable)
        self.unstable = self.unstable or zeroed
        return ticks, mask

    def after_step(self, physics, random_state):
        self.step_count += 1
        data = physics.data
        if not self.unstable:
            warnings = sum(int(data.warning[i].number) for i in range(int(mujoco.mjtWarning.mjNWARNING)))
            self.unstable = bool(
                warnings > 0
                or not np.isfinite(data.qpos).all()
                or not np.isfinite(data.qvel).all()
                or np.abs(data.qvel[self._arm_dofs]).max() > self.config.unstable_qvel
            )
        if not self.unstable:
            self._update_outcome(physics)
        else:  # the state is meaningless: keep the last stable reward, no success
            self.success = False

    def _update_outcome(self, physics):
        cfg = self.config
        interest = self._in_target(site_pose(physics, self.panda.interest_site))  # [7] true X_TI
        self._true_interest = interest
        self._reward = float(pose_reward(interest, self._goal, cfg.reward.w_p, cfg.reward.w_q))
        pos_err = float(np.linalg.norm(interest[:3] - self._goal[:3]))
        ang_err = float(poses.quat_angle(self._goal[3:], interest[3:]))
        self.success = pos_err < cfg.success_position_tol and ang_err < cfg.success_angle_tol

    @property
    def true_interest_pose(self) -> np.ndarray:
        """The red shape's true pose in T after the last step, ``[7]`` (what reward and success use)."""
        return self._true_interest.copy()

    def get_reward(self, physics) -> float:
        return self._reward

    def get_discount(self, physics) -> float:
        return 0.0 if self.success else 1.0

    def should_terminate_episode(self, physics) -> bool:
        return self.success or self.unstable or self.step_count >= self.config.max_steps
