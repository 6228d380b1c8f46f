"""The family of insertion tasks: named variants of the scene, each with its own start region and goal frame.

Every task is one red shape, the pocket of its blue and green walls and the clearance (all from the layout
registry, :data:`~torchrl_residual.envs.scene.layout.POLYCUBES`), the board's place on the floor (the goal
frame T) and the start region of the red shape in T. A task is a factory of :class:`UbongoEnvConfig`, as
dm_control's ``manipulation`` builds its variants: ``TASKS[name].config(**overrides)``, or
``make_env(task=name)``. Each task is calibrated like the paper's (Sec. IV-B): the ProMP nominal of its
demonstrations fails at the low gains and succeeds with stiff ones (``python -m
torchrl_residual.envs.tools.nominal_check --task <name>``).

* ``screw`` (the default): the right-handed screw tetracube in an L pocket, 1.5 mm per side (the paper's);
* ``screw_mirrored``: its mirror image in the mirrored pocket (the other chirality), another board place;
* ``bar``: a straight bar of 4 cubes with a handle, the longest footprint: yaw matters most;
* ``tight``: the screw at 1.0 mm per side, another board place.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchrl_residual.demos import DEFAULT_DEMOS, StartRegion
from torchrl_residual.envs.config import UbongoEnvConfig
from torchrl_residual.envs.robot.gains import UnmodelledEffects
from torchrl_residual.envs.scene.layout import SceneConfig

__all__ = ["DEFAULT_TASK", "InsertionTask", "TASKS", "demos_cache_dir", "get_task", "task_demonstrations"]

DEFAULT_TASK = "screw"
#: Where the shipped demonstration sets lie (``<task>.npz``; the default task's is ``default.npz``).
SHIPPED_DEMOS = DEFAULT_DEMOS.parent
#: The recording of every task's demonstrations: ``python -m torchrl_residual.demos.record --task <name>``.
DEMOS_NUM, DEMOS_SEED = 5, 0


@dataclass(frozen=True)
class InsertionTask:
    """One insertion task: the scene (shapes, clearance, board place) and the start region of the red shape.

    Args:
        name: the registry key (``env.task``).
        description: one line for the docs and the report.
        scene: the :class:`SceneConfig` (shapes from :data:`~torchrl_residual.envs.scene.layout.POLYCUBES`,
            ``clearance``, ``board_position``: where T lies on the floor).
        start_region: where the red shape starts, in T (the env's resets and the demonstrator's starts).
        effects: the unmodelled effects (:class:`UnmodelledEffects`; the grasp error is the task's own).
        demos: the file name of its shipped demonstrations in :data:`SHIPPED_DEMOS`, or ``None``: they are
            recorded on first use into :func:`demos_cache_dir` (:func:`task_demonstrations`).

    Examples:
        >>> from torchrl_residual.envs.scene.tasks import TASKS
        >>> cfg = TASKS["tight"].config(gains="high")
        >>> cfg.scene.clearance, cfg.gains.translational_stiffness[0]
        (0.001, 2000.0)
    """

    name: str
    description: str
    scene: SceneConfig = field(default_factory=SceneConfig)
    start_region: StartRegion = field(default_factory=StartRegion)
    demos: str | None = None
    effects: UnmodelledEffects = field(default_factory=UnmodelledEffects)

    def config(self, **overrides: Any) -> UbongoEnvConfig:
        """The task's :class:`UbongoEnvConfig` with ``overrides`` applied (:meth:`UbongoEnvConfig.replace`:
        a dict for a section updates only the keys it names)."""
        base = UbongoEnvConfig(scene=self.scene, start_region=self.start_region, effects=self.effects)
        return base.replace(**overrides)


def _screw(**scene: Any) -> SceneConfig:
    return SceneConfig(red_shape="screw_right", blue_shape="blue_frame", green_shape="green_frame", **scene)


#: The insertion tasks by name.
TASKS: dict[str, InsertionTask] = {
    task.name: task
    for task in (
        InsertionTask(
            "screw",
            "the right-handed screw tetracube in an L pocket, 1.5 mm clearance per side (the paper's set-up)",
            _screw(),
            StartRegion(),
            DEFAULT_DEMOS.name,
        ),
        InsertionTask(
            "screw_mirrored",
            "the screw's mirror image: the left-handed screw in the mirrored pocket, grasp error mirrored",
            SceneConfig(
                red_shape="screw_right_mirrored",
                blue_shape="blue_frame_mirrored",
                green_shape="green_frame_mirrored",
                board_position=(0.5, 0.1),
            ),
            StartRegion(center=(0.01, -0.01, 0.15)),
            "screw_mirrored.npz",
            # the default grasp error mirrored too: (x, y, z) -> (x, -y, z), the yaw negated
            UnmodelledEffects(grasp_position_error=(0.001, 0.0005, 0.0), grasp_yaw_error_deg=-1.0),
        ),
        InsertionTask(
            "bar",
            "a straight bar of 4 cubes with a handle in a 1 x 4 pocket: yaw matters most (about 1 degree)",
            SceneConfig(
                red_shape="bar",
                blue_shape="bar_frame_blue",
                green_shape="bar_frame_green",
                board_position=(0.45, -0.08),
            ),
            StartRegion(half_extent=(0.02, 0.03, 0.02), max_angle_deg=(2.0, 2.0, 4.0)),
            "bar.npz",
        ),
        InsertionTask(
            "tight",
            "the screw at 1.0 mm clearance per side",
            _screw(clearance=0.001, board_position=(0.55, 0.05)),
            StartRegion(half_extent=(0.025, 0.025, 0.02)),
            "tight.npz",
        ),
    )
}


def get_task(name: str, key: str = "task") -> InsertionTask:
    """The registered task ``name``; ``ValueError`` naming ``key`` and the known tasks otherwise."""
    if not isinstance(name, str) or name not in TASKS:
        raise ValueError(f"{key}: unknown task {name!r}; known tasks: {sorted(TASKS)}")
    return TASKS[name]


def demos_cache_dir() -> Path:
    """Where demonstrations recorded on first use are kept: ``$TORCHRL_RESIDUAL_CACHE/demos``, else
    ``$XDG_CACHE_HOME/torchrl_residual/demos`` (``~/.cache`` by default)."""
    root = os.environ.get("TORCHRL_RESIDUAL_CACHE")
    if root:
        return Path(root) / "demos"
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "torchrl_residual" / "demos"


def task_demonstrations(name: str, record: bool = True, key: str = "task") -> Path:
    """The demonstration set of task ``name``: the shipped file, else the cached recording, else (with
    ``record``) the scripted demonstrator's ``DEMOS_NUM`` demonstrations from the task's start region,
    recorded into the cache once (``python -m torchrl_residual.demos.record --task <name>`` does the same).

    Raises:
        ValueError: naming ``key``: an unknown task, or a task without demonstrations when ``record`` is
            false (the message gives the command that records them).
    """
    task = get_task(name, key)
    if task.demos is not None and (SHIPPED_DEMOS / task.demos).exists():
        return SHIPPED_DEMOS / task.demos
    cached = demos_cache_dir() / f"{task.name}.npz"
    if cached.exists():
        return cached
    if not record:
        raise ValueError(
            f"{key}: task {name!r} has no demonstrations (none shipped, none in {cached.parent}); record "
            f"them with: python -m torchrl_residual.demos.record --task {name} --out {cached}"
        )
    from torchrl_residual.demos import record_demonstrations, save_demonstrations

    demos = record_demonstrations(DEMOS_NUM, seed=DEMOS_SEED, region=task.start_region)
    return save_demonstrations(demos, cached)
