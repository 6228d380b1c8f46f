"""Demonstrations of the interest object I in the target frame T: data, files, start region, demonstrator.

Paper, Sec. III-B and IV: trajectories of the pose of the interest object I (the red shape) in the
frame of the target object T, recorded by motion capture from different starts. Format and checks:
``docs/demonstrations.md``.
"""

from pathlib import Path

from torchrl_residual.demos.dataset import (
    CSV_COLUMNS,
    FORMAT_VERSION,
    MIN_DEMONSTRATIONS,
    load_demonstrations,
    read_csv_demonstration,
    save_demonstrations,
    write_csv_demonstration,
)
from torchrl_residual.demos.demonstration import MIN_SAMPLES, QUAT_NORM_TOL, Demonstration
from torchrl_residual.demos.demonstrator import (
    DemonstratorConfig,
    DemonstratorOutput,
    ScriptedDemonstrator,
    minimum_jerk,
    record_demonstrations,
)
from torchrl_residual.demos.region import GOAL_POSE, StartRegion

DEFAULT_DEMOS: Path = Path(__file__).resolve().parent / "data" / "default.npz"
"""The shipped data set: ``record_demonstrations(5, seed=0)`` saved with :func:`save_demonstrations`."""

__all__ = [
    "CSV_COLUMNS",
    "DEFAULT_DEMOS",
    "FORMAT_VERSION",
    "GOAL_POSE",
    "MIN_DEMONSTRATIONS",
    "MIN_SAMPLES",
    "QUAT_NORM_TOL",
    "Demonstration",
    "DemonstratorConfig",
    "DemonstratorOutput",
    "ScriptedDemonstrator",
    "StartRegion",
    "load_demonstrations",
    "minimum_jerk",
    "read_csv_demonstration",
    "record_demonstrations",
    "save_demonstrations",
    "write_csv_demonstration",
]
