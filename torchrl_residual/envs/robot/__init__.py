"""The robot and its control: the Franka Panda entity, its kinematics, the impedance law and the 1 kHz loop.

* :mod:`~torchrl_residual.envs.robot.panda`: the Panda entity (MJCF in ``assets/``) holding the red shape;
* :mod:`~torchrl_residual.envs.robot.kinematics`: its DH kinematics and the inverse kinematics of the starts;
* :mod:`~torchrl_residual.envs.robot.gains`: the impedance gains and the unmodelled effects;
* :mod:`~torchrl_residual.envs.robot.impedance_law`: the pure Cartesian impedance law;
* :mod:`~torchrl_residual.envs.robot.arm`: the arm's joints and bodies in a compiled model;
* :mod:`~torchrl_residual.envs.robot.controller`: the 1 kHz control loop, and
  :mod:`~torchrl_residual.envs.robot.native` its C version.

Importing this package imports none of them (dm_control reads ``MUJOCO_GL`` at its first import).
"""
