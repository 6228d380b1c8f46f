"""The simulated Panda block insertion (paper Sec. IV-A): composer task, TorchRL env and tools.

``make_env(config=None, seed=None, from_pixels=False, task=None, **overrides)`` returns the TorchRL env
(:class:`UbongoEnv`) of the dm_control composer task :class:`UbongoInsertion`, configured by
:class:`UbongoEnvConfig`. Modules, from the model up:

* :mod:`~torchrl_residual.envs.robot`: the robot and its control (the Panda entity, its kinematics, the
  gains and the unmodelled effects, the impedance law, the 1 kHz loop and its C version);
* :mod:`~torchrl_residual.envs.scene`: the scene and its tasks (the polycubes, the board and the arena, the
  composer task, the task family :data:`~torchrl_residual.envs.scene.tasks.TASKS`);
* the TorchRL env: :mod:`~torchrl_residual.envs.config` (:class:`UbongoEnvConfig`),
  :mod:`~torchrl_residual.envs.environment` (the composer environment), :mod:`~torchrl_residual.envs.env`
  (:class:`UbongoEnv`, :func:`make_env`), :mod:`~torchrl_residual.envs.poses` (NumPy pose helpers);
* :mod:`~torchrl_residual.envs.tools`: the command-line tools (the nominal check, the episode video).

The names below are imported on first use, so that importing this package does not import dm_control: the
command-line tools set ``MUJOCO_GL`` before dm_control reads it.
"""

import importlib
import os

_EXPORTS = {
    "make_env": "torchrl_residual.envs.env",
    "UbongoEnv": "torchrl_residual.envs.env",
    "UbongoEnvConfig": "torchrl_residual.envs.config",
    "RewardWeights": "torchrl_residual.envs.config",
    "Workspace": "torchrl_residual.envs.config",
    "UbongoInsertion": "torchrl_residual.envs.scene.task",
    "pose_reward": "torchrl_residual.envs.scene.task",
    "ImpedanceGains": "torchrl_residual.envs.robot.gains",
    "UnmodelledEffects": "torchrl_residual.envs.robot.gains",
    "impedance_torque": "torchrl_residual.envs.robot.impedance_law",
    "TASKS": "torchrl_residual.envs.scene.tasks",
    "InsertionTask": "torchrl_residual.envs.scene.tasks",
}

__all__ = [*_EXPORTS, "headless_rendering"]


def headless_rendering() -> None:
    """Render with EGL, without a display, unless ``MUJOCO_GL`` says otherwise.

    For entry points: dm_control reads ``MUJOCO_GL`` when it is first imported, so call this before.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
