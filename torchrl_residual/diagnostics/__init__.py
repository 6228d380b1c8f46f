"""Tools that measure the learning problem, not part of training: scripted residuals, deviation replays and
failure modes, each a CLI (``python -m torchrl_residual.diagnostics.scripted``, ``... .deviations``)."""

from .deviations import Deviation, critic_values, replay_deviations, return_to_go, summarize
from .modes import failure_modes
from .scripted import checkpoint_learner, constant_residual, feedback_residual

__all__ = [
    "feedback_residual",
    "constant_residual",
    "checkpoint_learner",
    "failure_modes",
    "Deviation",
    "return_to_go",
    "replay_deviations",
    "critic_values",
    "summarize",
]
