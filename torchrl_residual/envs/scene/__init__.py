"""The scene and its tasks, in the parts of dm_control's ``manipulation``: props, the arena, the tasks.

* :mod:`~torchrl_residual.envs.scene.layout`: the polycubes (the props' shapes) and :class:`SceneConfig`;
* :mod:`~torchrl_residual.envs.scene.board`: the board entity (the target object) and the arena;
* :mod:`~torchrl_residual.envs.scene.task`: the composer task of one insertion;
* :mod:`~torchrl_residual.envs.scene.tasks`: the family of insertion tasks (``env.task``).

Importing this package imports none of them (dm_control reads ``MUJOCO_GL`` at its first import).
"""
