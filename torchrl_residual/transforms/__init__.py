"""Residual composition as reusable TorchRL transforms (paper, Sec. III-D to III-F).

``nominal -> gate -> composition``: a nominal (:class:`ProMPNominal` or any :class:`NominalPolicy`) writes
the nominal action, a gate writes the adaptation parameters ``alpha``/``beta``, and an inverse-only
composition (:class:`PoseComposition` for poses, :class:`ResidualAction` for vectors) maps the agent's
residual in [-1, 1] to the env action. :func:`make_residual_env` stacks them. See ``docs/transforms.md``.
"""

from .composition import PoseComposition, ResidualAction
from .factory import default_policy_obs_keys, make_residual_env
from .gates import AlwaysOnGate, DelayedGate, DistanceGate, Gate, NominalOnlyGate, TimeGate, VarianceGate
from .nominal import NominalPolicy, ProMPNominal, chi2_quantile

__all__ = ["ProMPNominal", "NominalPolicy", "chi2_quantile", "PoseComposition", "ResidualAction"]
__all__ += ["Gate", "AlwaysOnGate", "NominalOnlyGate", "VarianceGate", "DistanceGate", "TimeGate"]
__all__ += ["DelayedGate", "make_residual_env", "default_policy_obs_keys"]
