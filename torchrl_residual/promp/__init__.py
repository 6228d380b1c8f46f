"""Object-centric ProMPs (paper Sec. III-B, III-D): position ProMP, average orientation, grasp composition.

Modules, composed in one direction: :mod:`~torchrl_residual.promp.checks` (input checks at the boundary),
:mod:`~torchrl_residual.promp.basis` (the basis functions of the phase),
:mod:`~torchrl_residual.promp.fitting` (learning from demonstrations),
:mod:`~torchrl_residual.promp.conditioning` (the Kalman-gain update),
:mod:`~torchrl_residual.promp.likelihood` (trajectory likelihood, basis-count search),
:mod:`~torchrl_residual.promp.promp` (the :class:`ProMP` that uses them),
:mod:`~torchrl_residual.promp.orientation` (the average orientation and the grasp) and
:mod:`~torchrl_residual.promp.plot` (the paper's Fig. 3).
"""

from torchrl_residual.promp.basis import BASIS_BANDWIDTH, BASIS_MARGIN, normalized_gaussian_basis
from torchrl_residual.promp.orientation import OrientationMean, interest_to_end_effector, resample_quaternions
from torchrl_residual.promp.promp import ProMP

__all__ = [
    "ProMP",
    "OrientationMean",
    "interest_to_end_effector",
    "normalized_gaussian_basis",
    "resample_quaternions",
    "BASIS_MARGIN",
    "BASIS_BANDWIDTH",
]
