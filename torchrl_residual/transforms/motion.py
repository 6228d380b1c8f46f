"""The last step's motion of a pose as an observation (a finite-difference velocity).

The paper's state is the end-effector pose alone; under a low-gain controller the arm's velocity and the
set-point filter are hidden state, so one pose is seen with very different futures. :class:`PoseDelta`
writes what the pose did over the last policy step,

.. math::
    \\Delta_t = [\\, p_t - p_{t-1},\\ q_t \\ominus q_{t-1} \\,] \\in \\mathbb{R}^6, \\qquad \\Delta_0 = 0,

(metres and axis-angle radians, world-frame difference), which with the pose gives a second-order state.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

from ..geometry import quat_difference
from ._base import require_key

__all__ = ["PoseDelta"]


class PoseDelta(Transform):
    """Writes ``out_key`` ``[*B, 6]``: the change of the pose ``in_key`` ``[*B, 7]`` over the last step.

    Args:
        in_key: the pose ``[x, y, z, qw, qx, qy, qz]`` observed at every step.
        out_key: where the difference is written (0 at reset).
    """

    def __init__(self, in_key: str = "ee_pose", out_key: str = "pose_delta"):
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.in_key, self.out_key = in_key, out_key

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.out_key] = Unbounded(
            shape=(*observation_spec.shape, 6), dtype=torch.float32, device=observation_spec.device
        )
        return observation_spec

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        shape = (*tensordict_reset.batch_size, 6)
        return tensordict_reset.set(self.out_key, torch.zeros(shape, device=tensordict_reset.device))

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        name = type(self).__name__
        before = require_key(tensordict, self.in_key, name, 7)  # [*B, 7] at t
        after = require_key(next_tensordict, self.in_key, name, 7)  # [*B, 7] at t + 1
        rotation = quat_difference(after[..., 3:], before[..., 3:])  # [*B, 3]
        delta = torch.cat([after[..., :3] - before[..., :3], rotation], -1)  # [*B, 6]
        return next_tensordict.set(self.out_key, delta.to(torch.float32))
