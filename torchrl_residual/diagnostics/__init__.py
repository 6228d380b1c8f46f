"""Tools that measure the learning problem, not part of training: scripted residuals, deviation replays,
failure modes and the step response, each a CLI (``python -m torchrl_residual.diagnostics.scripted``,
``... .deviations``, ``... .step_response``).

The names below are imported on first use, so that ``python -m`` runs each tool's module once, as
``__main__``, and not a second time through this package.
"""

import importlib

_EXPORTS = {
    "feedback_residual": "scripted",
    "constant_residual": "scripted",
    "checkpoint_learner": "scripted",
    "failure_modes": "modes",
    "Deviation": "deviations",
    "return_to_go": "deviations",
    "replay_deviations": "deviations",
    "critic_values": "deviations",
    "summarize": "deviations",
}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
