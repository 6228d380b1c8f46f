"""The composer environment of the Ubongo insertion: composer's step with the control step in one call.

:class:`UbongoEnvironment` runs :class:`~torchrl_residual.envs.scene.task.UbongoInsertion` like a plain
``composer.Environment`` but hands the 100 controller ticks of a policy step to the native loop at once.
"""

from __future__ import annotations

import dm_env
import mujoco
from absl import logging
from dm_control import composer
from dm_control.rl import control

from torchrl_residual.envs.scene.task import UbongoInsertion

__all__ = ["UbongoEnvironment"]


class UbongoEnvironment(composer.Environment):
    """``composer.Environment`` whose control step runs the controller's loop in one call.

    With the task's controller on the native loop (``controller.loop == "native"``), :meth:`step` does what
    ``composer.Environment.step`` does (``before_step``, the observation schedule, ``after_step``, reward,
    discount, termination, a ``PhysicsError`` on a new MuJoCo warning) but replaces the ``n`` Python
    ``before_substep`` + ``physics.step()`` calls by :meth:`UbongoInsertion.control_step`. It falls back to
    composer's own step when that would change the semantics: the Python loop, ``legacy_step=False``, any
    ``before_substep``/``after_substep`` hook of an entity or an extra hook, or an observable sampled inside
    the control step (only the default schedule, one sample at the end, can skip the intermediate updates).

    The adapter re-implements composer's step with its internals: ``_hooks`` and the hooks' entity and extra
    lists, ``_observation_updater`` (``_step_counter``, ``_enabled_list``, ``update_schedule``),
    ``_n_sub_steps``, ``_legacy_step``, ``_substep``, ``_reset_next_step``, ``_physics_proxy`` and the
    physics' ``_warnings_cause_exception``. ``pyproject.toml`` bounds ``dm-control`` to the tested minor
    version for that reason, and the tests ``test_native_env_free_space_episode_equals_python_loop``,
    ``test_native_env_contact_episode_equals_python_loop`` and ``test_native_env_blow_up_like_composer``
    (``tests/test_native_loop.py``) guard it: they run the same episodes under composer's own
    ``composer.Environment`` and under this class and compare every time step.

    Examples:
        >>> from torchrl_residual.envs import UbongoEnvConfig
        >>> from torchrl_residual.envs.environment import UbongoEnvironment
        >>> from torchrl_residual.envs.scene.task import UbongoInsertion
        >>> task = UbongoInsertion(UbongoEnvConfig(max_steps=2))
        >>> env = UbongoEnvironment(task, time_limit=float("inf"), strip_singleton_obs_buffer_dim=True)
        >>> timestep = env.reset()
        >>> timestep = env.step(timestep.observation["ee_pose"])  # hold the start pose
        >>> sorted(timestep.observation)
        ['ee_pose', 'interest_pose', 'step_count', 'success', 'unstable']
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
