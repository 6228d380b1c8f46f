"""The simulated Panda block insertion (paper Sec. IV-A): composer task, TorchRL env and tools.

``make_env(config=None, seed=None, from_pixels=False, **overrides)`` returns the TorchRL env
(:class:`UbongoEnv`) of the dm_control composer task :class:`UbongoInsertion`, configured by
:class:`UbongoEnvConfig`. Modules, from the model up:

* :mod:`~torchrl_residual.envs.layout` (scene configuration, polycubes), :mod:`~torchrl_residual.envs.panda`
  (the robot entity), :mod:`~torchrl_residual.envs.scene` (the board entity and the arena),
  :mod:`~torchrl_residual.envs.kinematics` (DH kinematics, IK), :mod:`~torchrl_residual.envs.poses` (NumPy
  pose helpers);
* :mod:`~torchrl_residual.envs.gains` (gains, unmodelled effects),
  :mod:`~torchrl_residual.envs.impedance_law` (the pure law), :mod:`~torchrl_residual.envs.arm` (the arm in a
  compiled model), :mod:`~torchrl_residual.envs.controller` (the 1 kHz loop),
  :mod:`~torchrl_residual.envs.native` (its C loop);
* :mod:`~torchrl_residual.envs.config`, :mod:`~torchrl_residual.envs.task`,
  :mod:`~torchrl_residual.envs.environment`, :mod:`~torchrl_residual.envs.env`;
* the command-line tools :mod:`~torchrl_residual.envs.nominal_check` and :mod:`~torchrl_residual.envs.video`.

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
    "UbongoInsertion": "torchrl_residual.envs.task",
    "pose_reward": "torchrl_residual.envs.task",
    "ImpedanceGains": "torchrl_residual.envs.gains",
    "UnmodelledEffects": "torchrl_residual.envs.gains",
    "impedance_torque": "torchrl_residual.envs.impedance_law",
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
